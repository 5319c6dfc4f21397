"""Constants the editor's tests share (a module, not conftest: ``from conftest import`` is ambiguous
when several test folders have one)."""

#: Map resolution (px) of the editor's test session: small enough for a quick solve, large enough
#: for pins and masks to be measured in pixels.
RESOLUTION = 256

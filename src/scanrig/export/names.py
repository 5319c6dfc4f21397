"""Exported target names: the rig's own (scan file) names, or Apple ARKit's 52 blend shapes.

``--names arkit`` renames each expression by :func:`arkit_names`, one rule over
:func:`scanrig.core.arkit_sources` (the one table of what scan names stand for;
nothing here repeats it).  For expression ``e`` with ARKit shapes ``S = arkit_sources(e)``:

1. ``S`` is one shape: ``e`` is exported under that shape's Swift name
   (``jawOpen``, ``eyeBlink_L`` -> ``eyeBlinkLeft``, ``smile_R`` (a
   ``--split-symmetric`` half) -> ``mouthSmileRight``, ``puff`` -> ``cheekPuff``);
2. ``S`` is both sides of one paired shape (an unsplit ``blink`` is
   ``eyeBlinkLeft`` + ``eyeBlinkRight``): ``e`` is exported under the
   side-less base name (``eyeBlink``, ``mouthSmile``).  One target cannot be two
   ARKit shapes; under the base name, scanrig's puppet (and any client using
   :func:`scanrig.core.canonical_name`) drives it with the mean of the two
   sides of a Live Link Face stream, without a mapping file.  Build with
   ``--split-symmetric`` to get true left/right targets;
3. ``S`` is several different shapes (``browsUp``: ``browInnerUp`` and both
   ``browOuterUp`` sides): ``e`` keeps its own name (no one ARKit shape is it);
4. ``S`` is empty (``surprise``, ``leaky``): ``e`` keeps its own name;
5. a name already taken (two expressions that are the same ARKit shape, e.g.
   ``pucker`` and ``kiss``): the first in rig order gets it, the others keep
   their own names.

Rules 3-5 are listed (:attr:`NameTable.unmapped`) by ``scanrig export`` so a
client knows which targets need a mapping of their own.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..core import ARKIT_BILATERAL, ScanrigError, arkit_sources, canonical_name

#: The name schemes ``scanrig export --names`` accepts.
NAME_SCHEMES = ("scan", "arkit")


@dataclass(frozen=True)
class NameTable:
    """How the rig's expressions are named in an export.

    Attributes
    ----------
    source : tuple of str
        The rig's expression names, in rig order.
    exported : tuple of str
        The exported target name of each, same order and length.
    rule : tuple of str
        Why (one of ``"scan"``, ``"arkit"``, ``"arkit-base"``, ``"several"``,
        ``"none"``, ``"taken"``; module docstring), same order.
    """

    source: tuple[str, ...]
    exported: tuple[str, ...]
    rule: tuple[str, ...]

    @property
    def unmapped(self) -> list[tuple[str, str]]:
        """``(expression, reason)`` of every expression exported under its own name although
        ARKit names were asked for (rules 3-5)."""
        reasons = {"several": "stands for several ARKit shapes: {}",
                   "none": "no ARKit shape", "taken": "{} is already another expression's name"}
        out = []
        for name, rule in zip(self.source, self.rule):
            if rule in reasons:
                shapes = arkit_sources(name)
                out.append((name, reasons[rule].format(" + ".join(shapes) if rule == "several" else
                                                       (shapes[0] if len(shapes) == 1 else _base(shapes)))))
        return out


def _base(shapes: tuple[str, ...]) -> str | None:
    """The paired ARKit base name when ``shapes`` is exactly its two sides, else None."""
    if len(shapes) != 2:
        return None
    for base in ARKIT_BILATERAL:
        if set(shapes) == {base + "Left", base + "Right"}:
            return base
    return None


def arkit_names(names: list[str] | tuple[str, ...]) -> NameTable:
    """The ARKit names of a rig's expressions (rules: module docstring).

    Parameters
    ----------
    names : sequence of str
        The rig's expression names (:attr:`scanrig.rig.Rig.names`), unique.

    Returns
    -------
    NameTable
        Exported names are unique, also under :func:`scanrig.core.canonical_name`
        (how :meth:`scanrig.rig.Rig.index` and the puppet match names).

    Raises
    ------
    scanrig.core.ScanrigError
        If two expressions are spelled as the same ARKit shape (``eyeBlink_L``
        and ``eyeBlinkLeft``), so the second can keep neither name.
    """
    names = list(names)
    wanted: list[tuple[str | None, str]] = []
    for n in names:
        shapes = arkit_sources(n)
        if len(shapes) == 1:
            wanted.append((shapes[0], "arkit"))
        elif _base(shapes) is not None:
            wanted.append((_base(shapes), "arkit-base"))
        else:
            wanted.append((None, "several" if shapes else "none"))
    # An expression already spelled as its ARKit name claims it before any renamed one does.
    order = sorted(range(len(names)),
                   key=lambda i: (wanted[i][0] is None or canonical_name(wanted[i][0]) != canonical_name(names[i]), i))
    taken = {canonical_name(names[i]) for i in range(len(names)) if wanted[i][0] is None}
    exported: list[str | None] = [None] * len(names)
    rule: list[str] = [w[1] for w in wanted]
    for i in order:
        target = wanted[i][0]
        if target is not None and canonical_name(target) not in taken:
            exported[i] = target
            taken.add(canonical_name(target))
    for i in range(len(names)):
        if exported[i] is None:
            if wanted[i][0] is not None:
                rule[i] = "taken"
            own = names[i]
            if canonical_name(own) in taken and wanted[i][0] is not None:
                raise ScanrigError(f"expression {own!r} cannot be exported under ARKit names: its own name is "
                                   f"taken by another expression spelled the same way (rename one of the scans)")
            exported[i] = own
            taken.add(canonical_name(own))
    return NameTable(tuple(names), tuple(exported), tuple(rule))  # type: ignore[arg-type]


def scan_names(names: list[str] | tuple[str, ...]) -> NameTable:
    """The identity table: every expression under its own (scan file) name."""
    return NameTable(tuple(names), tuple(names), tuple("scan" for _ in names))


def name_table(names: list[str] | tuple[str, ...], scheme: str) -> NameTable:
    """:func:`scan_names` or :func:`arkit_names` by ``scheme`` (``"scan"`` or ``"arkit"``).

    Raises
    ------
    ValueError
        For another scheme.
    """
    if scheme == "scan":
        return scan_names(names)
    if scheme == "arkit":
        return arkit_names(names)
    raise ValueError(f"unknown name scheme {scheme!r} (use one of {', '.join(NAME_SCHEMES)})")


def arkit_table_markdown() -> str:
    """The ARKit naming table for the documentation: what each usual scan name
    (:data:`scanrig.core.COMMON_EXPRESSIONS`) is exported as, unsplit and as the
    ``_L`` / ``_R`` halves of ``--split-symmetric``."""
    from ..core import COMMON_EXPRESSIONS

    rows = ["| rig expression | `--names arkit` | `<name>_L` / `<name>_R` halves |", "|---|---|---|"]
    for n in COMMON_EXPRESSIONS:
        t = arkit_names([n])
        own = f"`{t.exported[0]}`" + ("" if t.rule[0] in ("arkit", "arkit-base") else " (own name, listed)")
        halves = [arkit_names([n + side]) for side in ("_L", "_R")]
        sided = " / ".join(f"`{h.exported[0]}`" for h in halves)
        rows.append(f"| `{n}` | {own} | {sided} |")
    return "\n".join(rows)

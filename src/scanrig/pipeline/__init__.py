"""The build: stages 2-8 composed, cached and written as one consistent rig folder.

* :mod:`.build`: :func:`build` (orchestration, threads, progress);
* :mod:`.results`: what the stages give for the neutral and each expression, and their cache records;
* :mod:`.cache`: the content-addressed cache;
* :mod:`.outputs`: the staging folder, then renames (never a half-written rig);
* :mod:`.report`: the HTML quality report.
"""

from .build import build, expression_scale
from .report import status
from .results import ExpressionFailure

__all__ = [
    "ExpressionFailure", "build", "expression_scale", "status",
]

"""The build: stages 2-8 composed, cached and written as one consistent rig folder.

* :mod:`.build`: the stage functions :func:`plan_build` → :class:`BuildPlan`, :func:`run_neutral`
  → :class:`NeutralStage`, :func:`run_expression` → :class:`ExpressionResult` or
  :class:`ExpressionFailure` (itself :func:`prepare_expression` → :class:`PreparedExpression`,
  then :func:`solve_expression`, which the editor re-runs after each edit), :func:`write_rig` →
  ``Rig``; and :func:`build`, which composes them in one process (threads, progress, Ctrl-C);
* :mod:`.results`: what the stages give for the neutral and each expression, and their cache records;
* :mod:`.cache`: the content-addressed cache;
* :mod:`.outputs`: the staging folder, then renames (never a half-written rig);
* :mod:`.report`: the HTML quality report.
"""

from .build import (OPTION_RANGES, BuildInterrupted, BuildOptions, BuildPlan, PreparedExpression, ProgressCallback,
                    build, cached_expression, expression_scale, plan_build, prepare_expression, run_expression,
                    run_neutral, solve_expression, suggest_name, write_rig)
from .report import status
from .results import ExpressionFailure, ExpressionResult, NeutralStage

__all__ = [
    "OPTION_RANGES", "BuildInterrupted", "BuildOptions", "BuildPlan", "ExpressionFailure", "ExpressionResult",
    "NeutralStage", "PreparedExpression", "ProgressCallback", "build", "cached_expression", "expression_scale",
    "plan_build", "prepare_expression", "run_expression", "run_neutral", "solve_expression", "status",
    "suggest_name", "write_rig",
]

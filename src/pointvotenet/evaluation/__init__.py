"""Judging poses: ADD(-S) recall (``add_recall``), BOP's average recalls (``bop_recall``) and
their error functions (``metrics``), the benchmark runs (``benchmark``), the classical peers
(``baselines``) and the overlays (``viz``).

Before the subpackages, ``pointvotenet.evaluation`` was the ADD(-S) module; its names still
resolve here, with a DeprecationWarning (import them from ``pointvotenet`` or
``pointvotenet.evaluation.add_recall``).
"""
from __future__ import annotations

_OLD_NAMES = ("Evaluation", "ObjectScore", "ProposalScore", "evaluate", "score_proposal", "chosen_objects",
              "estimates_by_frame", "frame_targets", "check_every_object_scored", "check_rows_in_split")


def __getattr__(name: str):
    if name in _OLD_NAMES:
        import warnings

        from pointvotenet.evaluation import add_recall

        warnings.warn(f"pointvotenet.evaluation.{name} moved to pointvotenet.evaluation.add_recall; import it from there",
                      DeprecationWarning, stacklevel=2)
        return getattr(add_recall, name)
    raise AttributeError(f"module 'pointvotenet.evaluation' has no attribute {name!r}")

"""The paper reproduction (``relaxmpc reproduce``): Section IV's tables and figures, the studies
built on them, and the paper's perspectives as experiments (:mod:`relaxmpc.paper.extensions`).
:class:`~relaxmpc.runs.Run` and :func:`~relaxmpc.runs.run_all` run closed loops on a local process pool with a resumable
data-only cache, for studies of one's own."""

from ..runs import Run, run_all
from .reproduction import reproduce
from .scenarios import five_robot_scenario, paper_problem, section_iv_scenario

__all__ = ["Run", "five_robot_scenario", "paper_problem", "reproduce", "run_all", "section_iv_scenario"]

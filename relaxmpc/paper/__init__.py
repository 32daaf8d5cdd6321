"""The paper reproduction (``relaxmpc reproduce``): Section IV's tables and figures and the
studies built on them."""

from .reproduction import five_robot_scenario, paper_problem, reproduce

__all__ = ["five_robot_scenario", "paper_problem", "reproduce"]

"""The structured evaluation of a problem for the SCP step: the block layout of its decision
vector (:mod:`~relaxmpc.evaluation.layout`) and the problem compiled into kernel tables and user
evaluators (:mod:`~relaxmpc.evaluation.program`)."""

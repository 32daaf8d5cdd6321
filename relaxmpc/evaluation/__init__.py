"""The structured evaluation of a problem for the SCP step: the block layout of its decision
vector (``relaxmpc.evaluation.layout``) and the problem compiled into kernel tables and user
evaluators (``relaxmpc.evaluation.program``)."""

"""The structured evaluation of a problem for the SCP step: the block layout of its decision
vector (``relaxmpc.evaluation.layout``) and the problem compiled into kernel tables and user
evaluators (``relaxmpc.evaluation.program``), with the residual curvature of a user
least-squares term by colored differences of its Jacobian (``relaxmpc.evaluation.differences``)."""

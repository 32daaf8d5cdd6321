"""Compiled (Numba) kernels: the distance MPC's objective and Hessian models edge by edge
(:mod:`~relaxmpc.kernels.distance`), block-sparse linear algebra on the follower graph
(:mod:`~relaxmpc.kernels.blocks`), the step QP by predicted active sets
(:mod:`~relaxmpc.kernels.activeset`) and by an interior-point method
(:mod:`~relaxmpc.kernels.interior`), and the SCP step and trust-region loop built from them
(:mod:`~relaxmpc.kernels.blockstep`)."""

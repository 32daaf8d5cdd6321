"""Compiled (Numba) kernels: the distance MPC's objective and Hessian models edge by edge
(:mod:`~relaxmpc.kernels.distance`) and band-storage linear algebra with the active-set step
(:mod:`~relaxmpc.kernels.banded`)."""

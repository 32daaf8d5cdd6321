"""Compiled (Numba) kernels of the structured SCP step: the evaluation of the built-in parts
(:mod:`~relaxmpc.kernels.evaluate`), block-sparse Cholesky (:mod:`~relaxmpc.kernels.blocks`), the
QP methods of the block routes (:mod:`~relaxmpc.kernels.activeset`, :mod:`~relaxmpc.kernels.dual`,
:mod:`~relaxmpc.kernels.interior`, chained in :mod:`~relaxmpc.kernels.chain`) and the compiled
trust-region loop (:mod:`~relaxmpc.kernels.loop`). Only the solver layer imports them."""

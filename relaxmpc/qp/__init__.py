"""QP routes: the step QP (:mod:`relaxmpc.qp.form`), solved by DAQP, PIQP, Clarabel or OSQP
through their own APIs, by CVXPY (the readable reference), or by the compiled methods on the
block layout (:mod:`relaxmpc.qp.block`); one file per route, registered in :data:`~relaxmpc.ROUTES` with
what each accepts (:mod:`relaxmpc.qp.routes`)."""

from __future__ import annotations

from .form import QP, BlockMatrix, QPResult, StepQP
from .routes import ROUTES, Route, check_route, default_route, get_solver

__all__ = ["QP", "QPResult", "ROUTES", "BlockMatrix", "Route", "StepQP", "check_route", "default_route",
           "get_solver", "available_backends"]


def _daqp():
    from .daqp_ import DaqpRoute

    return DaqpRoute()


def _piqp():
    from .piqp_ import PiqpRoute

    return PiqpRoute()


def _clarabel():
    from .clarabel_ import ClarabelRoute

    return ClarabelRoute()


def _osqp():
    from .osqp_ import OsqpRoute

    return OsqpRoute()


def _cvxpy(solver: str):
    def make():
        from .cvxpy_ import CvxpyRoute

        return CvxpyRoute(solver)

    return make


def _block(name: str):
    def make():
        from .block import BlockRoute

        return BlockRoute(name)

    return make


ROUTES.register("block", Route(
    "block", _block("block"), "compiled chain on the block layout: closed form, predicted active set, dual method "
    "(small QPs), interior point with an exact polish; PIQP when all decline", soft_rows="penalty",
    needs_definite=True, compiled=True, fallback="piqp", methods=7))
ROUTES.register("block-activeset", Route(
    "block-activeset", _block("block-activeset"), "compiled: closed form, then the working set predicted from "
    "the previous QP (or the tight constraints) with primal-dual corrections", soft_rows="hard-first",
    needs_definite=True, compiled=True, methods=1))
ROUTES.register("block-dual", Route(
    "block-dual", _block("block-dual"), "compiled Goldfarb-Idnani dual active set from the block factor "
    "(small QPs)", soft_rows="hard-first", needs_definite=True, compiled=True, max_vars=64, methods=2))
ROUTES.register("block-ipm", Route(
    "block-ipm", _block("block-ipm"), "compiled Mehrotra interior point on the block factor (general rows by "
    "Woodbury), its active set polished exactly", soft_rows="penalty", needs_definite=True, compiled=True,
    methods=4))
ROUTES.register("daqp", Route("daqp", _daqp, "DAQP, dense dual active set (small QPs)"))
ROUTES.register("piqp", Route("piqp", _piqp, "PIQP proximal interior point, dense or sparse"))
ROUTES.register("clarabel", Route("clarabel", _clarabel, "Clarabel interior point, with cones", cones=True))
ROUTES.register("osqp", Route("osqp", _osqp, "OSQP operator splitting (ADMM), polished"))
ROUTES.register("cvxpy-clarabel", Route("cvxpy-clarabel", _cvxpy("clarabel"), "CVXPY + Clarabel (reference)",
                                        cones=True, reference=True))
ROUTES.register("cvxpy-piqp", Route("cvxpy-piqp", _cvxpy("piqp"), "CVXPY + PIQP (reference)", reference=True))
ROUTES.register("cvxpy-osqp", Route("cvxpy-osqp", _cvxpy("osqp"), "CVXPY + OSQP (reference)", reference=True))

BACKENDS = tuple(ROUTES.names())


def available_backends() -> list[str]:
    """The registered QP route names."""
    return ROUTES.names()

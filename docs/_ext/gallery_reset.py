"""Sphinx-gallery's reset hook: each example runs with relaxmpc's registries as they are built
in, so that what an example registers (its own method, relaxation, ...) leaks neither into the
next example nor into the API reference."""


def _registries():
    import relaxmpc.qp
    import relaxmpc.relaxations
    import relaxmpc.sim.estimators
    import relaxmpc.sim.paths
    import relaxmpc.sim.plant
    import relaxmpc.sim.strategies
    import relaxmpc.solvers
    from relaxmpc.modelling import constraints, models, terms

    return (relaxmpc.solvers.METHODS, relaxmpc.relaxations.RELAXATIONS, relaxmpc.qp.ROUTES,
            relaxmpc.sim.strategies.STRATEGIES, relaxmpc.sim.paths.PATHS, relaxmpc.sim.plant.PLANTS,
            relaxmpc.sim.estimators.ESTIMATORS, terms.COSTS, constraints.CONSTRAINTS, models.MODELS)


_BUILT_IN = [(registry, registry.snapshot()) for registry in _registries()]


def restore_registries(gallery_conf, fname, when=None):
    """Restore every registry to its built-in entries (before and after each example)."""
    for registry, snapshot in _BUILT_IN:
        registry.restore(snapshot)

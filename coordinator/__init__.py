"""The coordinator: CMA-ES jobs served to stateless workers over Zenoh (see :mod:`coordinator.service`)."""

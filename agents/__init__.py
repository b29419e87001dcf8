"""Robot agents: the pure numerical core (:mod:`agents.core`) and, beside it, the Zenoh node."""

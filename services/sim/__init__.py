"""The simulated side of the keys: the simulator service (:mod:`.simulator`) and the ``swarm sim`` launcher
(:mod:`.launcher`: router, simulator and one agent process per robot)."""

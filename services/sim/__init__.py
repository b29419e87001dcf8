"""The simulated side of the keys: the simulator service (:mod:`.simulator`), the ``swarm sim`` launcher
(:mod:`.launcher`: router, simulator and one agent process per robot), and virtual range-and-bearing
sensing from poses (:mod:`.sensing`, ``swarm sense``)."""

"""Operating a swarm: who is alive on the bus (``swarm status``), and (next) compose files, certificates, access control."""

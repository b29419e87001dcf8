"""Services: the experiment engine, the simulator, gateways, recorder and the `swarm` CLI."""

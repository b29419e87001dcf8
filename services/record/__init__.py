"""Recordings: the MCAP recorder (:mod:`.recorder`), reading and recovering MCAP files (:mod:`.mcap_io`),
Foxglove's schemas written beside the swarm's (:mod:`.foxglove`), and replay onto the bus (:mod:`.replay`)."""

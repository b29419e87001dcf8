"""Everything that runs beside the agents, in rooms by what it serves: ``cli`` (the ``swarm`` command),
``config`` (scenarios, Zenoh options, process runtime), ``sim`` (simulator and launcher), ``record``
(MCAP recording, recovery, replay) and ``offline`` (experiments, analysis, refilter, plots)."""

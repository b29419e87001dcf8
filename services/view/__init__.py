"""``swarm view``: the live swarm for people watching it.

- :mod:`services.view.server`: one page (``static/``: HTML, CSS, plain JavaScript, package data) and a
  WebSocket streaming a compact state, from :class:`services.view.server.ViewState`;
- :mod:`services.view.foxglove_live`: the live swarm on a Foxglove WebSocket server (``--foxglove``).
"""

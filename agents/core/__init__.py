"""The numerical core of Bayesian rendezvous.

Pure numpy (and filterpy for sigma-point weights): no Zenoh, no msgspec. Every
function takes arrays with a leading batch axis, so one robot process (batch 1)
and a thousand Monte Carlo runs share one code path. Every random draw goes
through an injected :class:`numpy.random.Generator`.
"""

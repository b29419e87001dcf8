"""Example controllers for the Bayesian rendezvous swarm (see the project's README, "Your own controller")."""

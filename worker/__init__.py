"""Stateless rollout workers of the distributed evaluation service (``approxik-worker``)."""

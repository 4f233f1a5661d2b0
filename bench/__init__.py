"""Bench automation: sessions on a PlantClient, steady state, limits, campaign runner, store."""

"""Wired pipelines (balancer, vehicle estimators) that ``edge run`` starts. Apps are handed their devices."""

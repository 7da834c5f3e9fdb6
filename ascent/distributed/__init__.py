"""Rollout collection on Ray: the same collector interface as ``ascent.rollout.Collector``."""

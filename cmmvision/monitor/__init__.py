"""Decisions over motion: policy, offline path check, the guard proxy, the live monitor."""

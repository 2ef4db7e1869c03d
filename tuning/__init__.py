"""Automatic controller-gain tuning (planned; see the project issues)."""

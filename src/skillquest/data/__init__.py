"""Demonstration files, windows of actions and observations, expert collection."""

"""Bulk enrollment jobs."""

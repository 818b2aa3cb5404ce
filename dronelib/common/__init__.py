"""Shared plumbing with no knowledge of the study: boundary checks, atomic writes, statistics."""

"""Packet assignment: scenarios, the paper's GA, and the baselines it is measured against."""

"""Experiments: scenarios that run the real nodes, record a bag, and report figures and plots."""

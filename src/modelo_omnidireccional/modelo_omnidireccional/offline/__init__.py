"""Offline: the whole system in one process (pipeline), replay of recorded bags through the nodes' logic, bag reading and writing."""

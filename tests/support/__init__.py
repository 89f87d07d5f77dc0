"""Test infrastructure shared by the test folders: processes, ports, waits."""

"""Depot collector: ``locomon-edge depot collect|close|router`` (``run`` = ``collect``); kept so existing commands keep working."""
import sys
from locomon_edge.depot.cli import collector_script
sys.exit(collector_script())

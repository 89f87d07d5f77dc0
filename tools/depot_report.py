"""Depot report: ``locomon-edge depot report`` (same flags); kept so existing commands keep working."""
import sys
from locomon_edge.depot.cli import report_script
sys.exit(report_script())

"""Cab display: ``locomon-edge cab`` (same flags); kept so existing commands keep working."""
import sys
from locomon_edge.cab.cli import script_main
sys.exit(script_main())

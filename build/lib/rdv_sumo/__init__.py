"""rdv-sumo: risk-sensitive air–ground rendezvous planning, co-simulated with Eclipse SUMO."""

__version__ = "0.1.0"

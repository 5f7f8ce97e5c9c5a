"""usv-swarm: co-simulation and deployment of swarms of unmanned surface vehicles."""

__version__ = "0.1.0"

"""Mission files: the YAML schema, loading, and errors that name the file and field."""

from swarmctl.mission.load import MissionError, load_mission
from swarmctl.mission.schema import Mission

__all__ = ["Mission", "MissionError", "load_mission"]

"""aatrack's dataset builder: stages that turn AU-AIR-format input into AU-AIR-Track artifacts."""

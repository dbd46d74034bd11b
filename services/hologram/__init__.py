"""The hologram service: trap commands in, quantised phase-only holograms out."""

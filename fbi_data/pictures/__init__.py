"""Pictures of stored data: the per-link tactile map, frame pictures and episode videos (``fbi-data inspect``)."""

"""Looking at a stored dataset: the scene of an episode and the browser viewer (``fbi-data view``)."""

"""The live viewer (``python -m nodes.viewer``) and the viewer messages of the records
(``nodes.viewer.views``): Foxglove's well-known schemas for Foxglove, Lichtblick and any
MCAP reader."""

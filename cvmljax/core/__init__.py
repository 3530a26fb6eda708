"""The bottom layer: atomic file writes, images, geometry, crops, stage records, worker processes
and the configuration dataclasses. Imports nothing else of cvmljax."""

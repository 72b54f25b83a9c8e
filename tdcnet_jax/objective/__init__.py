"""The training objective of the paper: masked depth losses and the surface-normal smooth loss
(``losses``), on the geometry of back-projected depth (``geometry``)."""

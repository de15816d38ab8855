"""priormap_perception package: the camera-map fusion model, its training and its serving."""

MODEL_VERSION = "priormap-perception/2"
"""What one seed trains; bumped when a change alters it (initialisation, architecture, losses).

Recorded by the ablation in every row, so that a row trained by older code is not resumed beside new ones.
/2 gave the map encoder and the fuser's first layer random streams of their own, so that with one seed the
rows with and without a prior start from the same weights everywhere else.
"""

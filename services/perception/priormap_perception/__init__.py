"""The perception service: the camera-map fusion model (`model/`), its training (`train/`) and serving.

It may import the kernel, the vehicle SDK (priors from the map-tile service) and, for training on a
local store, the map-tile service in-process.
"""

MODEL_VERSION = "priormap-perception/4"
"""What one seed trains; bumped when a change alters it (initialisation, architecture, losses).

Recorded by the ablation in every row, so that a row trained by older code is not resumed beside new ones.
/2 gave the map encoder and the fuser's first layer random streams of their own, so that with one seed the
rows with and without a prior start from the same weights everywhere else. /3 starts the fuser's map weights
at zero and its camera weights as the camera-only fuser's, and draws the prior's training masks from a stream
of their own: with one seed, a row with a prior starts as the same function as the camera-only row and sees
the same image masks. Camera-only rows train as under /2.
"""

"""The perception service: frames in, boxes and map polylines out, with the prior map fetched per frame."""

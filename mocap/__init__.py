"""Motion capture: the model (noise, occlusion, outage) and, in the live arena, its service."""

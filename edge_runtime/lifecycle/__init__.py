"""Models in the field: the gate a candidate passes, the model folder, the canary, and the swaps it decides."""

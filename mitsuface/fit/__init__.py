"""Fitting the model to photographs: energy terms, schedule, the optimisation loop."""

"""Synthetic training data: floor plans and furniture, the command samplers
(:mod:`~sslang.synth.sampler`), walks through the scene, the simulated scan and the
dataset writer (``sslang synth``)."""

"""Synthetic multi-view hand datasets: renderer, scene randomisation, pose prior, camera rigs, generator.

See :mod:`handmvnet.synth.generate` for the dataset generator behind ``handmvnet synth`` and
docs/native_format.md for the format it writes.
"""

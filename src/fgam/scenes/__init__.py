"""The scene families behind :mod:`fgam.synth`: one module per family, and what they share.

Use :func:`fgam.synth.render_scene` and :func:`fgam.synth.write_synthetic_dataset`; each
family module has a ``render(rng, shape, look, glare)`` and a ``LOOKS`` table.
"""

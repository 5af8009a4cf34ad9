"""Training of the refiner and scorer networks on pairs synthesised with the renderer
(``bop-oneviewall train refine|score``): synth.py (data), losses.py (L_refine, L_conf), loop.py
(Adam, checkpoints in the FoundationPose layout, learning curve, resume), cli.py."""

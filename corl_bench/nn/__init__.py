"""Shared neural-network room: the temporal U-Net, Gaussian diffusion and the per-machine precision
choice. CoD, the planners and the generative replays all build on these; nothing here knows of
tasks, streams or algorithms."""

"""mi_nerf: NeRF on Mitsuba 3 and Dr.Jit."""

"""mi_nerf: NeRF on Mitsuba 3 and Dr.Jit, with datasets that carry exact depth.

The package is layered; each subpackage imports only those listed before it:

- ``errors``, ``backend``, ``config``: user errors (and fault injection for the tests), the
  Dr.Jit/Mitsuba backend, the run config;
- ``data``: dataset files, cameras, rays, surface samples, dataset generation, built-in scenes;
- ``fields``: the radiance fields (MLP, hash grid) and the layers they are built of;
- ``memory``: the memory plan (chunk sizes, peak estimates);
- ``rendering``: ray sampling, culling, the occupancy grid, compositing, packed marching, images;
- ``losses``, ``model``: the loss terms, and the model that wires fields and rendering;
- ``geometry``: meshes, PLY files, visibility, camera paths and videos;
- ``evaluation``: image and depth metrics, depth-eval, mesh-eval, plots;
- ``training``: the step, the loop and its hooks, checkpoints and run folders;
- ``studies``: the reference's staged pipeline, experiments, sweeps and report tables;
- ``viewer``: the web viewer of a trained run and of a training (viser);
- ``cli``: the ``mi-nerf`` command.

Importing the package points Dr.Jit at a working libLLVM (:func:`mi_nerf.backend.prepare_llvm`)
before anything can import Dr.Jit, and stops OpenBLAS's threads spinning after each product
(:func:`mi_nerf.backend.prepare_openblas`) before anything can import numpy.
"""

from mi_nerf import backend as _backend

_backend.prepare_llvm()
_backend.prepare_openblas()

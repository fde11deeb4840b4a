"""The web viewer of a trained run (``mi-nerf view``) and of a training (``mi-nerf train --view``).

- :mod:`~mi_nerf.viewer.viewpoints`: the browser's (viser's, OpenCV) camera and mi_nerf's
  Blender cameras in one convention;
- :mod:`~mi_nerf.viewer.outputs`: what a frame shows (colour, depth, opacity, depth error);
- :mod:`~mi_nerf.viewer.session`: the shared scene, the browser tabs and their progressive frames;
- :mod:`~mi_nerf.viewer.serve`: the server's address checks and ``mi-nerf view``'s loop;
- :mod:`~mi_nerf.viewer.training_view`: the training hook that renders between steps.
"""

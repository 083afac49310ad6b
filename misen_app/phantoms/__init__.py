"""Digital phantoms with ground truth: the head CT phantom (demo case) and the anthropomorphic skull.

- :mod:`misen_app.phantoms.head`: ``HeadPhantomParams``, ``generate_head_phantom``, ``write_head_phantom``
- :mod:`misen_app.phantoms.skull`: ``SkullPhantomParams``, ``generate_skull_phantom``, ``write_skull_phantom``
- :mod:`misen_app.phantoms.demo`: ``load_demo_case``, ``load_skull_case`` (cached in ``paths.cache_dir()``)
- :mod:`misen_app.phantoms.anatomy` (signed distance fields of the head), :mod:`~misen_app.phantoms.sdf`
  (primitives and smooth CSG), :mod:`~misen_app.phantoms.raster` (block-sparse anti-aliased rasteriser)
"""

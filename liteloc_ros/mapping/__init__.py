# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Offline mapping, one stage a module (hloc style), chained by :mod:`.pipeline` (``liteloc-map``).

1. :mod:`.descriptors`: cached dense descriptor maps of the training images.
2. :mod:`.init_points`: initial points (SfM points, depth, or triangulation) with features.
3. :mod:`.train`: feature-field optimisation with adaptive density control.
4. :mod:`.landmarks`: landmark sampling (scored Gaussians around random anchors).
5. :mod:`.train_detector`: self-supervised scene-specific detector.

After the map file is written, :mod:`.report` draws its report beside it (reading the map only).

Every stage has ``main(conf, ..., overwrite=False) -> Path``, logs its configuration, reuses
its output unless ``overwrite`` and runs as ``python -m liteloc_ros.mapping.<stage>``.
"""

# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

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

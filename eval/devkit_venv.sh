#!/usr/bin/env bash
# A throwaway venv with nuscenes-devkit (it pins numpy<2, so it cannot live in .venv), for
#   workbench bench read --devkit-python /tmp/devkit-venv/bin/python
# and for regenerating tests/fixtures/devkit_reference/ with its make_reference.py.
# The devkit is installed without its own pins (--no-deps: they conflict with current Pythons); the packages
# that `import nuscenes` and its NuScenes / export_2d_annotations_as_json paths need are installed here, in
# one resolver run so they all agree with numpy<2. The last line proves the venv imports the devkit.
set -euo pipefail
venv=${1:-/tmp/devkit-venv}
python3 -m venv "$venv"
"$venv/bin/pip" install -q --upgrade pip
"$venv/bin/pip" install -q --no-deps nuscenes-devkit==1.2.0
"$venv/bin/pip" install -q 'numpy<2' pyquaternion shapely matplotlib 'opencv-python-headless<4.11' tqdm \
    scikit-learn scipy cachetools pycocotools Pillow descartes fire
"$venv/bin/python" -c "
import numpy, nuscenes
from nuscenes.nuscenes import NuScenes
from nuscenes.scripts import export_2d_annotations_as_json
print('devkit venv ready:', '$venv', 'numpy', numpy.__version__)"

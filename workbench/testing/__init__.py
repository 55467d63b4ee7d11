"""Test assets that ship with the package, all built locally (nothing is downloaded):

* :mod:`workbench.testing.tiny_models` - a locally trained tokenizer, tiny Qwen2.5-VL, Qwen2-VL and native
  InternVL models (processor + model, each family's special tokens) and a tiny Qwen2 causal LM with a ChatML
  template.
* :mod:`workbench.testing.tiny_vlm` - a tiny instruct set built by the real builder + the matching tiny VLM of
  each family (VLM recipe tests, ``bench train-vlm``).
* :mod:`workbench.testing.tiny_vision` - a tiny torchvision ViT backbone saved as safetensors.
* :mod:`workbench.testing.synthetic` - nuScenes-scale table sets and CARLA route folders (``bench read``).
* :mod:`workbench.testing.camera_logs` - a multi-camera native log with known geometry (instruction builder).
* :mod:`workbench.testing.drive_logs` - image-less highway-like episodes (memory and contrastive builders).
* :mod:`workbench.testing.sim_scenes` - hand-placed highway-env scenes and the frame and facts they give (paths,
  lanes, D).

``tests/conftest.py`` builds each model once per test run (session-scoped fixtures).
"""

"""sslang.neural: the SceneScript network in plain PyTorch, its training and its checkpoints.

- :mod:`.sparse`, :mod:`.encoder`: sparse 3D convolutions and the voxel encoder
- :mod:`.decoder`: the transformer decoder with a KV cache
- :mod:`.model`: :class:`SceneScriptModel`, its config and presets
- :mod:`.data`: ASE scene folders as a torch Dataset, augmentation, batching
- :mod:`.checkpoint`: safetensors checkpoints that know their language
- :mod:`.train`: training (single process or torchrun DDP)
- :mod:`.inference`: :class:`Predictor`, point clouds in, scenes out

Needs ``pip install 'sslang[neural]'`` (torch, safetensors).
"""

"""Shared by bench_stage1.py / bench_stage2.py: the torch twins run in float32."""


class Float32Torch:
    """``torch`` with ``float64`` meaning ``float32``: a twin (which names torch.float64 explicitly) in float32."""
    def __init__(self, torch):
        self._torch = torch

    def __getattr__(self, name):
        return self._torch.float32 if name == "float64" else getattr(self._torch, name)

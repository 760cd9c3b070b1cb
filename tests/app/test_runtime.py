"""The API process runs torch with subnormals flushed (create_app sets it)."""

import torch

from app.config import Settings
from app.main import create_app
from learning.runtime import subnormals_flushed


def test_api_process_flushes_subnormals(tmp_path):
    torch.set_flush_denormal(False)
    try:
        create_app(Settings(data_dir=tmp_path / "var")).state.engine.dispose()
        assert subnormals_flushed()
    finally:
        torch.set_flush_denormal(True)

"""The client's request types (``bcserve_client.requests``) and ``bcserve train --help`` are what
the server's /openapi.json says, so they cannot drift from the config dataclasses."""

from __future__ import annotations

import subprocess
import sys
from typing import get_args, get_type_hints

from typer.testing import CliRunner

from app.cli import cli
from app.config import Settings
from app.main import create_app
from app.schemas.client_types import TARGET, render
from bcserve_client import requests
from learning.algos.registry import ALGORITHMS
from learning.models.registry import FAMILIES
from learning.train.config import PRESETS

REGENERATE = "python -m app.schemas.client_types"


def test_the_client_file_is_rendered_from_the_servers_document(tmp_path):
    document = create_app(Settings(data_dir=tmp_path)).openapi()  # what /openapi.json serves
    assert TARGET.read_text() == render(document), f"{TARGET} is stale: run `{REGENERATE}`"


def test_the_types_follow_the_registries():
    assert requests.POLICY_TYPES == tuple(FAMILIES)
    assert requests.ALGORITHMS == tuple(ALGORITHMS)
    assert requests.PRESETS == tuple(PRESETS)
    for name, family in FAMILIES.items():
        documented = set(requests.FAMILY_OPTIONS[name]) | set(requests.COMMON_OPTIONS)
        assert documented >= set(family.config.option_names())
    gmm = get_type_hints(requests.GmmTrainConfig, include_extras=True)
    assert gmm["num_modes"] is int and "hidden_dims" in gmm
    (literal,) = get_args(gmm["policy_type"])  # Required[Literal["gmm"]]: discriminates the union
    assert get_args(literal) == ("gmm",)
    assert len(get_args(requests.TrainConfig)) == len(FAMILIES)


def test_the_client_types_import_without_the_server():
    code = ("import sys, bcserve_client.requests; "
            "print(sorted(m for m in ('fastapi', 'pydantic', 'torch', 'app') if m in sys.modules))")
    client_dir = TARGET.parents[1]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=client_dir)
    assert out.stdout.strip() == "[]", out


def test_train_help_lists_every_family_and_algorithm_option():
    result = CliRunner().invoke(cli, ["train", "--help"], env={"COLUMNS": "400", "TERM": "dumb"})
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    every = (*requests.FAMILY_OPTIONS.values(), *requests.ALGORITHM_OPTIONS.values(), requests.COMMON_OPTIONS)
    for names in every:
        for name in names:
            assert name in text, name
    assert " | ".join(FAMILIES) in text and " | ".join(ALGORITHMS) in text

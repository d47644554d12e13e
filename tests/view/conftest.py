"""Small real folders for the view tests: a drive run, an evaluation and a staged learning run.

Each is made once per session by dilu's own commands (a fake OpenAI server stands in for
the model, highway-fast-v0 for the simulator, a hashing embedder for the text model) and
copied for a test that changes it.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from dilu.cli import main
from dilu.config import SETTINGS, HighwaySetting
from dilu.eval.config import parse_config
from dilu.eval.protocol import run_experiment
from dilu.memory import load_seed_experiences
from dilu.memory.embedders import make_embedder
from dilu.memory.faiss_store import FaissMemoryStore
from dilu.testing.openai_server import FakeOpenAIServer

SETTING = "view-light"
LIGHT = HighwaySetting(
    name=SETTING, env_id="highway-fast-v0", lanes=3, density=1.0, vehicles_count=12,
    simulation_frequency=5,
)  # fmt: skip
"""Light traffic on few simulation steps: a real highway-env at a tenth of the protocol's cost."""
REPLIES = [
    "The lane ahead is clear, so I keep going.\nFinal decision: 1",
    "A car is close ahead, so I slow down.\nFinal decision: 4",
]


def _store(path: Path) -> Path:
    store = FaissMemoryStore(make_embedder("hashing"), path)
    store.add(load_seed_experiences())
    store.save()
    return path


def _llm(server: FakeOpenAIServer) -> list[str]:
    return ["--llm", "openai", "--base-url", server.base_url, "--model", "fake", "--timeout", "5"]


@pytest.fixture(scope="session")
def made(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Path]]:
    root = tmp_path_factory.mktemp("view-folders")
    # The commands resolve settings by name; the light one is known only while they run.
    SETTINGS[SETTING] = LIGHT
    memory = _store(root / "memory")
    drive = root / "drive"
    learn = root / "learn"
    with FakeOpenAIServer(reply=REPLIES) as server:
        common = ["--setting", SETTING, "--quiet", *_llm(server)]
        assert main(["drive", *common, "--seeds", "31", "--max-steps", "4", "--memory", str(memory),
                     "--few-shot", "2", "--out", str(drive)]) == 0  # fmt: skip
        assert main(["learn", *common, "--seeds", "41", "42", "--max-steps", "6",
                     "--memory", str(root / "learn-memory"), "--embedder", "hashing",
                     "--mode", "staged", "--staged-out", str(root / "staged"),
                     "--reflector", "teacher", "--success-every", "2", "--few-shot", "2",
                     "--out", str(learn)]) == 0  # fmt: skip
    config = parse_config(
        {
            "name": "view-test",
            "allow_scripted": True,
            "seeds": [51, 52],
            "max_steps": 4,
            "settings": [LIGHT.model_dump(mode="json")],
            "baselines": [],
            "detail": "full",
            "plots": False,
            "runner": {"kind": "sequential"},
            "agents": [
                {
                    "name": "steady",
                    "kind": "dilu",
                    "memory": str(memory),
                    "shots": 2,
                    "llm": {"kind": "scripted", "replies": [REPLIES[0]]},
                },
                {
                    "name": "careful",
                    "kind": "dilu",
                    "memory": str(memory),
                    "shots": 2,
                    "llm": {"kind": "scripted", "replies": REPLIES},
                },
            ],
        }  # fmt: skip
    )
    evaluation = root / "eval"
    try:
        run_experiment(config, evaluation)
    finally:
        del SETTINGS[SETTING]
    yield {"root": root, "memory": memory, "drive": drive, "learn": learn, "eval": evaluation}


@pytest.fixture
def light() -> tuple[HighwaySetting, list[str]]:
    """The light setting the folders use, and the fake model's replies."""
    return LIGHT, list(REPLIES)


@pytest.fixture
def copy(made: dict[str, Path], tmp_path: Path) -> dict[str, Path]:
    """The session's folders copied for one test; configs point at the copied stores."""
    target = tmp_path / "folders"
    shutil.copytree(made["root"], target)
    for name in ("drive", "learn"):
        path = target / name / "config.json"
        config = json.loads(path.read_text())
        for key in ("memory", "staged_out"):
            if config.get(key):
                config[key] = str(target / Path(config[key]).name)
        path.write_text(json.dumps(config))
    experiment = target / "eval" / "experiment.json"
    text = experiment.read_text().replace(str(made["memory"]), str(target / "memory"))
    experiment.write_text(text)
    return {
        k: target / v.relative_to(made["root"]) if k != "root" else target for k, v in made.items()
    }

"""The public API is a visible decision: renaming or removing a name must change this test."""

import subprocess
import sys

import dilu

EXPECTED = {
    "Action",
    "ActionDecoder",
    "ActionParseError",
    "Completion",
    "ConfigError",
    "ConstantPolicy",
    "Decision",
    "DecisionPath",
    "DecodeResult",
    "DecodeStatus",
    "Descriptor",
    "DiLuError",
    "DriverAgent",
    "Embedder",
    "Environment",
    "EpisodeOutcome",
    "EpisodeResult",
    "Experience",
    "ExperienceKind",
    "FaissMemoryStore",
    "FinalLineDecoder",
    "GenerationSettings",
    "HighwayDescriptor",
    "HighwayEnvironment",
    "HighwaySetting",
    "LLMClient",
    "LLMError",
    "LlamaCppClient",
    "MemoryStore",
    "MemoryStoreError",
    "Message",
    "OpenAICompatibleClient",
    "PROTOCOL_SEEDS",
    "Policy",
    "PromptBuilder",
    "Provenance",
    "Recall",
    "Reflection",
    "Reflector",
    "Rejection",
    "SETTINGS",
    "ScenarioText",
    "Scene",
    "SimulatorError",
    "StepOutcome",
    "StepRecord",
    "VehicleState",
    "__version__",
    "resolve_setting",
    "run_episode",
}


def test_all_is_locked():
    assert set(dilu.__all__) == EXPECTED
    assert len(dilu.__all__) == len(set(dilu.__all__))


def test_every_name_resolves():
    for name in dilu.__all__:
        if name == "LlamaCppClient":
            continue  # needs the optional llama extra; resolved in its own tests
        assert getattr(dilu, name) is not None, name


def test_import_is_light():
    code = (
        "import sys, dilu; heavy = [m for m in ('torch', 'sentence_transformers', 'llama_cpp', "
        "'highway_env', 'faiss', 'chromadb', 'ray') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_memory_contract_error_is_exported_from_dilu_testing():
    import dilu.testing
    from dilu.testing import MemoryContractError
    from dilu.testing.memory_checks import MemoryContractError as defined

    assert MemoryContractError is defined and "MemoryContractError" in dilu.testing.__all__

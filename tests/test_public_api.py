"""The public API is a visible decision: renaming or removing a name must change this test."""

import inspect
import subprocess
import sys

import dilu

EXPECTED = {
    "Action",
    "ActionDecoder",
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
    "FastPath",
    "FinalLineDecoder",
    "GenerationSettings",
    "HighwayDescriptor",
    "HighwayEnvironment",
    "HighwaySetting",
    "LLMClient",
    "LLMError",
    "Learner",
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
    "SafetyGuard",
    "ScenarioText",
    "Scene",
    "SimulatorError",
    "StepOutcome",
    "StepRecord",
    "TeacherDriver",
    "VehicleState",
    "__version__",
    "evaluate",
    "resolve_setting",
    "run_episode",
}


def test_all_is_locked():
    assert set(dilu.__all__) == EXPECTED
    assert len(dilu.__all__) == len(set(dilu.__all__))


def test_every_public_attribute_is_exported():
    """Nothing public hides outside __all__: only dilu's own submodules are left out."""
    import dilu.eval  # noqa: F401 - loaded submodules become attributes too

    stray = [
        name
        for name, value in vars(dilu).items()
        if not name.startswith("_")
        and name not in dilu.__all__
        and not (inspect.ismodule(value) and value.__name__.startswith("dilu."))
    ]
    assert stray == []


def test_the_headline_features_are_the_library_s_own():
    from dilu.eval import evaluate
    from dilu.fast_path import FastPath
    from dilu.learning import Learner
    from dilu.safety import SafetyGuard
    from dilu.teacher import TeacherDriver

    assert (dilu.Learner, dilu.evaluate, dilu.TeacherDriver) == (Learner, evaluate, TeacherDriver)
    assert (dilu.SafetyGuard, dilu.FastPath) == (SafetyGuard, FastPath)


def test_every_name_resolves():
    for name in dilu.__all__:
        if name == "LlamaCppClient":
            continue  # needs the optional llama extra; resolved in its own tests
        assert getattr(dilu, name) is not None, name


def test_import_is_light():
    code = (
        "import sys, dilu; heavy = [m for m in ('torch', 'sentence_transformers', 'llama_cpp', "
        "'highway_env', 'faiss', 'chromadb', 'ray', 'dilu.eval', 'dilu.learning', "
        "'dilu.teacher') if m in sys.modules]; print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_the_memory_contract_error_is_exported_from_dilu_testing():
    import dilu.testing
    from dilu.testing import MemoryContractError
    from dilu.testing.memory_checks import MemoryContractError as defined

    assert MemoryContractError is defined and "MemoryContractError" in dilu.testing.__all__

"""Which LLM a driver uses, as data: the embedded model, an OpenAI-compatible server, or a script.

`dilu.build.build_llm` makes the client a spec describes; evaluation configs and the
command line's LLM options both become these specs. Specs are hashable, so an
`LLMClientPool` can share one client per server (or per shared embedded model) among the
episodes of a run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from dilu.llm.openai_compat import ChoiceMode

__all__ = ["EmbeddedLLMSpec", "LLMSpec", "OpenAILLMSpec", "ScriptedLLMSpec"]


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EmbeddedLLMSpec(_Spec):
    """The in-process llama.cpp model (`LlamaCppClient`), offline.

    Attributes:
        model_path: a GGUF file or a packaged model name; ``None`` is the packaged
            default model.
        temperature: sampling temperature.
        max_tokens: most tokens per answer; ``None`` is the client's default.
        n_threads: CPU threads for the model; ``None`` is all cores.
        prompt_cache_mib: RAM for earlier prompts' KV states (`LlamaCppClient`);
            ``None`` is the client's default, ``0`` keeps only the live cache.
        flash_attn: llama.cpp's flash attention (`LlamaCppClient`); ``None`` is the
            client's default (off).
        lora: a GGUF LoRA adapter applied at load (``dilu distill export`` writes
            one; a distilled model's name brings its own).
        shared: the episodes of an evaluation that run in one process use one client
            (`dilu.llm.LLMClientPool`): the model is loaded once per process and the
            prompt cache carries over from one episode to the next, so the examples an
            earlier episode recalled are not processed again. The client serves one
            request at a time, so the thread runner's threads then take turns on it;
            suits the sequential runner and the process runner with one thread per
            process. The decisions are the same up to floating-point near-ties, and
            which near-ties flip can depend on the order the episodes ran in.
    """

    kind: Literal["embedded"] = "embedded"
    model_path: str | None = None
    temperature: float = Field(0.0, ge=0)
    max_tokens: int | None = Field(None, ge=1)
    n_threads: int | None = Field(None, ge=1)
    prompt_cache_mib: float | None = Field(None, ge=0)
    flash_attn: bool | None = None
    lora: str | None = None
    shared: bool = False

    def label(self) -> str:
        """The model as reports name it."""
        name = Path(self.model_path).stem if self.model_path else "embedded"
        return f"{name}+{Path(self.lora).stem}" if self.lora else name


class OpenAILLMSpec(_Spec):
    """Any OpenAI-compatible server (`OpenAICompatibleClient`).

    The API key is read from the environment variable ``api_key_env`` when the client
    is built; it is never part of the spec or of any output.

    Attributes:
        base_url: the API root, e.g. ``http://127.0.0.1:8000/v1``.
        model: the model name on the server.
        api_key_env: the environment variable holding the key, if one is needed.
        temperature: sampling temperature.
        max_tokens: most tokens per answer; ``None`` is the client's default.
        timeout: seconds per request.
        max_retries: retries on timeouts, 429 and 5xx answers.
        choice_mode: how a re-ask constrains the answer to the action ids (`ChoiceMode`).
    """

    kind: Literal["openai"] = "openai"
    base_url: str
    model: str
    api_key_env: str | None = "OPENAI_API_KEY"
    temperature: float = Field(0.0, ge=0)
    max_tokens: int | None = Field(None, ge=1)
    timeout: float = Field(60.0, gt=0)
    max_retries: int = Field(3, ge=0)
    choice_mode: ChoiceMode = "none"

    @field_validator("base_url")
    @classmethod
    def _http(cls, base_url: str) -> str:
        if not base_url.startswith(("http://", "https://")):
            raise ValueError(
                f"base_url {base_url!r} is not an HTTP URL; use e.g. 'http://127.0.0.1:8000/v1'"
            )
        return base_url

    def label(self) -> str:
        """The model as reports name it."""
        return self.model


class ScriptedLLMSpec(_Spec):
    """A scripted model (`dilu.llm.scripted.ScriptedLLM`) for CI and tests, never a real result.

    An evaluation config accepts it only with ``allow_scripted = true``.

    Attributes:
        replies: the answers, in turn.
        cycle: repeat the replies forever.
        model: the model name it reports.
    """

    kind: Literal["scripted"] = "scripted"
    replies: list[str] = Field(min_length=1)
    cycle: bool = True
    model: str = "scripted"

    def label(self) -> str:
        """The model as reports name it."""
        return self.model


LLMSpec = Annotated[EmbeddedLLMSpec | OpenAILLMSpec | ScriptedLLMSpec, Field(discriminator="kind")]
"""Which LLM a DiLu agent uses, chosen by ``kind``: ``embedded``, ``openai`` or ``scripted``."""

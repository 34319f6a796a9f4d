"""One typed training request, from the command line to the loop: ``TrainRequest(recipe, options, dataset, guidance)``.

Why a request: a run used to travel as ~25 keyword arguments, forwarded untyped from the command
line through :class:`modhub.Hub` to :mod:`modhub.training.run` and hashed on the way into the
run-folder name. Now it is one validated object: :class:`modhub.algos.recipes.RecipeSpec` (which
recipe, and the settings asked for on top of its defaults), :class:`RunOptions` (the loop's
settings, declared once here: the CLI builds its train commands' options from these fields),
the data ref and the guidance (or TD policy) ref. An unknown or misspelt setting fails here,
naming the field. The hub names a run's folder by the digest of the request's canonical JSON
with its refs pinned to sha256 (:meth:`TrainRequest.identity`), so the same request resumes in
the same folder and any other gets its own.

Torch-free on purpose: the command line imports this module to build its options.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from modhub.algos.recipes import RecipeSpec, cli
from modhub.config import FrozenConfig
from modhub.errors import ConfigError

Precision = Literal["fp32", "bf16"]
#: an interrupted long run loses at most this many steps (a few MB per checkpoint)
DEFAULT_CKPT_EVERY = 10_000


def parse_seeds(text: str | Sequence[int] | None) -> tuple[int, ...] | None:
    """``"0,1,2"`` (or a sequence) -> ``(0, 1, 2)``; None when not given. Distinct non-negative integers only."""
    if text is None:
        return None
    if isinstance(text, str):
        try:
            seeds = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            raise ConfigError(f"--seeds expects comma-separated integers (e.g. --seeds 0,1,2), got {text!r}") from None
    else:
        seeds = [int(x) for x in text]
    if not seeds or any(x < 0 for x in seeds) or len(set(seeds)) != len(seeds):
        shown = text if isinstance(text, str) else ",".join(map(str, seeds))
        raise ConfigError(f"--seeds needs distinct non-negative integers (e.g. --seeds 0,1,2), got {shown!r}")
    return tuple(seeds)


class RunOptions(FrozenConfig):
    """How a run trains, whatever the recipe: budget, seeds, batch, precision, device, curve and checkpoints.

    The one declaration of the loop's options: :mod:`modhub.cli.train` makes each field with a
    ``cli`` entry an option of ``train``, ``train-diffusion`` and ``train-guidance`` (the eval
    fields only where a policy is trained). ``batch_size=None`` is the recipe's published batch.
    """

    steps: int = Field(ge=1, json_schema_extra=cli("--steps", "Gradient steps.", show_default=False))
    seed: int = Field(0, ge=0, json_schema_extra=cli("--seed", "Seed (network init, batches, noise)."))
    seeds: tuple[int, ...] | None = Field(None, json_schema_extra=cli(
        "--seeds", "Train these seeds as one stacked model in one process (one stored version per seed; overrides "
        "--seed).", metavar="S,S,...", show_default=False, cli_type="str"))
    batch_size: int | None = Field(None, ge=1, json_schema_extra=cli(
        "--batch-size", "Batch size (default: the algorithm's published one: 256, IDQL 512).", show_default=False))
    precision: Precision = Field("fp32", json_schema_extra=cli(
        "--precision", "bf16: CPU bf16 autocast with fp32 master weights (faster matmuls on CPUs with "
        "AMX/AVX512-BF16)."))
    device: str = Field("cpu", description="where the networks and the batches live (resolved: cpu, cuda, cuda:N)",
                        json_schema_extra=cli("--device", "Where the networks and batches live: auto (CUDA if torch "
                                              "sees a GPU), cpu, cuda or cuda:N.", cli_default="auto"))
    cuda_graphs: bool = Field(False, json_schema_extra=cli(
        "--cuda-graphs", "CUDA only: compile each network with CUDA graphs (torch.compile mode reduce-overhead)."))
    eval_every: int | None = Field(None, ge=1, json_schema_extra=cli(
        "--eval-every", "Learning curve: roll the policy out in the dataset's environment every N steps (and at the "
        "end); the points go to the artifact's details.evals.", show_default=False))
    eval_episodes: int = Field(5, ge=1, json_schema_extra=cli("--eval-episodes", "Episodes per learning-curve point."))
    eval_envs: int | None = Field(None, ge=1, description="environments stepped together (None: min(episodes, 5))")
    eval_seed: int = Field(10_000, ge=0, description="the curve's first episode seed (far from the final eval's)")
    ckpt_every: int | None = Field(DEFAULT_CKPT_EVERY, ge=1, description="checkpoint period (None: at the end only)")
    log_every: int = Field(100, ge=1, description="steps per logged window")
    threads: int | None = Field(None, ge=1, description="torch intra-op threads (None: the process's setting)")

    @field_validator("seeds", mode="before")
    @classmethod
    def _parse_seeds(cls, value: Any) -> Any:
        return parse_seeds(value)

    @property
    def seed_list(self) -> tuple[int, ...]:
        """The seeds this run trains: ``seeds`` (a members run), else ``(seed,)``."""
        return self.seeds if self.seeds is not None else (self.seed,)

    def identity(self) -> dict[str, Any]:
        """These options as they pin a run directory (``run.json``), with the run's batch resolved.

        Fields added later are left out at their defaults, so a run interrupted under an older
        modhub still resumes under this one; the members' seeds are pinned by the run itself.
        """
        out = {k: v for k, v in self.model_dump(mode="json").items()
               if k in ("steps", "seed", "batch_size", "ckpt_every", "log_every", "threads", "eval_every",
                        "precision", "device", "cuda_graphs")}
        for key, default in (("precision", "fp32"), ("device", "cpu"), ("cuda_graphs", False)):
            if out[key] == default:
                del out[key]
        return out


class TrainRequest(FrozenConfig):
    """A training run as asked for: the recipe and its settings, the loop options, and what it trains on.

    ``dataset``, ``guidance`` (gfdt, unfreeze, gai) and ``policy`` (a TD critic of that diffusion
    policy) are refs; the hub pins them to ``sha256`` refs before naming the run folder.
    ``force`` trains past a FAIL alignment verdict (recorded).
    """

    recipe: RecipeSpec
    options: RunOptions
    dataset: str | None = Field(None, description="the data ref (None: data handed over in memory)")
    guidance: str | tuple[str, ...] | None = Field(None, description=(
        "the pretrained guidance ref (gfdt, unfreeze, gai); a members run (seeds) may name one per seed, in seed "
        "order (``REF,REF,...`` on the command line), each member then guided by its own"))
    policy: str | None = Field(None, description="td only: the diffusion policy whose critic to learn")
    force: bool = False

    @field_validator("guidance", mode="before")
    @classmethod
    def _parse_guidance(cls, value: Any) -> Any:
        """``"a,b,c"`` (a ref never holds a comma) -> ``("a", "b", "c")``; a list -> a tuple."""
        if isinstance(value, str) and "," in value:
            return tuple(part.strip() for part in value.split(","))
        if isinstance(value, list):
            return tuple(value)
        return value

    @model_validator(mode="after")
    def _one_guidance_per_member(self) -> TrainRequest:
        """Guidance per member: exactly one ref per seed of a members run (a single ref guides every member)."""
        if isinstance(self.guidance, tuple):
            seeds = self.options.seeds
            if seeds is None:
                raise ValueError(f"{len(self.guidance)} guidance refs name one per member seed; give the members' "
                                 "seeds (--seeds S,S,...) or a single --guidance REF")
            if len(self.guidance) != len(seeds):
                raise ValueError(f"{len(self.guidance)} guidance refs for {len(seeds)} seeds "
                                 f"({','.join(map(str, seeds))}): give one per seed, in seed order")
            if any(not ref for ref in self.guidance):
                raise ValueError(f"an empty guidance ref in {','.join(self.guidance)!r}")
        return self

    @classmethod
    def of(cls, **fields: Any) -> TrainRequest:
        """A request from flat keywords (``algo=``, ``mode=``, ``steps=``, ``hidden=``, ...): the Python API's entry.

        Each keyword goes to the model that declares it; an unknown one is refused, naming the ones that exist.
        """
        parts: dict[str, dict[str, Any]] = {"recipe": {}, "options": {}, "request": {}}
        owners = (("recipe", RecipeSpec), ("options", RunOptions), ("request", cls))
        for key, value in fields.items():
            owner = next((name for name, model in owners if key in model.model_fields), None)
            if owner is None or key in ("recipe", "options"):
                known = sorted({*RecipeSpec.model_fields, *RunOptions.model_fields, "dataset", "guidance", "policy",
                                "force"})
                raise ConfigError(f"unknown training option {key!r}; the options are {', '.join(known)}")
            if owner == "recipe" and key == "overrides" and value is None:
                continue
            parts[owner][key] = value
        try:
            return cls.model_validate({**parts["request"], "recipe": parts["recipe"], "options": parts["options"]})
        except ValidationError as exc:
            lines = [(f"{'.'.join(str(x) for x in e['loc'])}: " if e["loc"] else "")
                     + str(e["msg"]).removeprefix("Value error, ") for e in exc.errors()]
            raise ConfigError("invalid training request: " + "; ".join(lines)) from None

    def pinned(self, refs: Mapping[str, str | tuple[str, ...] | None]) -> TrainRequest:
        """The request with ``dataset``/``guidance``/``policy`` replaced by the given (pinned) refs."""
        return self.model_copy(update=dict(refs))

    def identity(self) -> dict[str, Any]:
        """The canonical form that names the run folder: every field that is not at its default."""
        return self.model_dump(mode="json", exclude_defaults=True)


__all__ = ["DEFAULT_CKPT_EVERY", "Precision", "RunOptions", "TrainRequest", "parse_seeds"]

"""Find an agent class by name without importing any model code until it is asked for.

An agent is named by

* a short name of the built-in registry (`constant_velocity`, `ego_status_mlp`, `log_replay`, `pdm_closed`,
  `diffadapter`, with a few aliases),
* a name registered by an installed package under the entry-point group `navsim_bridge.agents`
  (value `module:Class`), or
* an import path `module:Class` (or `module.Class`).

`AgentSpec` is what crosses process boundaries (worker processes, Ray actors): the import path and the
constructor's keyword arguments, both plain data. The class is imported only in `AgentSpec.build()`, so
`navsim_bridge` never imports torch or the model package at import time.
"""
from __future__ import annotations

import difflib
import importlib
import inspect
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Mapping

ENTRY_POINT_GROUP = "navsim_bridge.agents"

BUILTIN_AGENTS: dict[str, str] = {
    "constant_velocity": "diffadapter_agent.agent.baselines:ConstantVelocityAgent",
    "ego_status_mlp": "diffadapter_agent.agent.baselines:EgoStatusMLPAgent",
    "log_replay": "diffadapter_agent.agent.baselines:LogReplayAgent",
    "pdm_closed": "diffadapter_agent.agent.baselines:PDMClosedAgent",
    "diffadapter": "diffadapter_agent.agent:DiffAdapterAgent",
}
ALIASES: dict[str, str] = {
    "cv": "constant_velocity",
    "constant_velocity_agent": "constant_velocity",
    "ego_mlp": "ego_status_mlp",
    "ego_status_mlp_agent": "ego_status_mlp",
    "human": "log_replay",
    "human_agent": "log_replay",
    "pdm": "pdm_closed",
    "diffadapter_agent": "diffadapter",
    "diffadapter_vla": "diffadapter",
}


class AgentLoadError(ValueError):
    """An agent name or import path cannot be resolved, imported or constructed."""


def _entry_points() -> dict[str, str]:
    try:
        eps = metadata.entry_points(group=ENTRY_POINT_GROUP)
    except TypeError:  # pragma: no cover - Python < 3.10 API
        eps = metadata.entry_points().get(ENTRY_POINT_GROUP, [])
    return {ep.name: ep.value for ep in eps}


def known_agents() -> dict[str, str]:
    """Every resolvable short name -> import path (built-ins, then entry points; entry points may add names)."""
    names = dict(BUILTIN_AGENTS)
    for name, value in _entry_points().items():
        names.setdefault(name, value)
    return names


def resolve_agent_path(name: str) -> str:
    """`module:Class` for a short name, alias, entry-point name or import path; clear error otherwise."""
    if ":" in name:
        return name
    canonical = ALIASES.get(name, name)
    registry = known_agents()
    if canonical in registry:
        return registry[canonical]
    if "." in name:  # module.Class
        module, _, cls = name.rpartition(".")
        return f"{module}:{cls}"
    choices = sorted(set(registry) | set(ALIASES))
    close = difflib.get_close_matches(name, choices, n=3)
    hint = f" Did you mean {', '.join(close)}?" if close else ""
    raise AgentLoadError(f"unknown agent {name!r}.{hint} Known agents: {', '.join(sorted(registry))}; "
                         f"or give an import path 'module:Class'.")


def import_agent_class(path: str) -> type:
    module_name, _, attr = path.partition(":")
    if not module_name or not attr:
        raise AgentLoadError(f"agent import path {path!r} must look like 'module:Class'")
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise AgentLoadError(f"cannot import agent module {module_name!r} ({err}); for the built-in agents "
                             f"install the model extra: pip install 'diffadapter-vla[model]'") from None
    try:
        return getattr(module, attr)
    except AttributeError:
        raise AgentLoadError(f"module {module_name!r} has no attribute {attr!r}") from None


AGENT_METHODS = ("initialize", "get_sensor_config")  # besides compute_trajectory or compute_trajectories


def check_agent_class(obj: Any, path: str) -> type:
    """`obj` itself when it looks like a NAVSIM agent class; else AgentLoadError saying what it is instead."""
    if not inspect.isclass(obj):
        raise AgentLoadError(f"{path} is not an agent class but a {type(obj).__name__}")
    missing = [m for m in AGENT_METHODS if not callable(getattr(obj, m, None))]
    if not any(callable(getattr(obj, m, None)) for m in ("compute_trajectory", "compute_trajectories")):
        missing.append("compute_trajectory")
    if missing:
        raise AgentLoadError(f"{path} is not an agent: class {obj.__name__} has no {', '.join(missing)} "
                             f"(an agent implements NAVSIM's AbstractAgent)")
    return obj


def coerce_argument(agent: str, name: str, value: Any, default: Any) -> Any:
    """`value` checked against the type of the parameter's default (int, float, bool, str; others pass).

    A float parameter also takes an int or a numeric string (YAML reads ``1e-4`` as a string); anything else of
    the wrong type is an AgentLoadError naming the argument.
    """
    if default is None or default is inspect.Parameter.empty or not isinstance(default, (bool, int, float, str)):
        return value
    expected = type(default)
    if expected is float and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(value, expected) and (expected is bool or not isinstance(value, bool)):
        return value
    raise AgentLoadError(f"agent {agent!r}: argument {name}={value!r} must be of type {expected.__name__} "
                         f"(default {default!r}), got {type(value).__name__}")


@dataclass(frozen=True)
class AgentSpec:
    """Picklable description of an agent: import path + constructor keyword arguments."""

    path: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_name(cls, name: str, checkpoint: str | None = None, device: str | None = None,
                  **kwargs: Any) -> "AgentSpec":
        """Resolve `name`; `checkpoint` becomes `checkpoint_path=` and `device` `device=` when the class takes them."""
        path = resolve_agent_path(name)
        agent_cls = check_agent_class(import_agent_class(path), path)
        params = inspect.signature(agent_cls.__init__).parameters
        takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
        extra = {k: coerce_argument(name, k, v, params[k].default) if k in params else v for k, v in kwargs.items()}
        if checkpoint is None and extra.get("checkpoint_path") is None and getattr(agent_cls, "requires_checkpoint",
                                                                                    False):
            raise AgentLoadError(f"agent {name!r} ({path}) needs trained weights: pass --checkpoint (a checkpoint "
                                 f"or training run directory); without one it would run on random weights")
        if checkpoint is not None:
            if "checkpoint_path" not in params and not takes_any:
                raise AgentLoadError(f"agent {name!r} ({path}) takes no checkpoint (no 'checkpoint_path' argument)")
            extra["checkpoint_path"] = str(checkpoint)
        if device is not None and ("device" in params or takes_any):
            extra["device"] = device
        unknown = [k for k in extra if k not in params and not takes_any]
        if unknown:
            raise AgentLoadError(f"agent {name!r} ({path}) has no argument(s) {', '.join(unknown)}; "
                                 f"it takes {', '.join(p for p in params if p != 'self') or 'none'}")
        return cls(path=path, kwargs=extra)

    def build(self) -> Any:
        """Import, construct and `initialize()` the agent."""
        agent_cls = import_agent_class(self.path)
        try:
            agent = agent_cls(**dict(self.kwargs))
        except TypeError as err:
            raise AgentLoadError(f"cannot construct {self.path} with {dict(self.kwargs)}: {err}") from None
        agent.initialize()
        return agent

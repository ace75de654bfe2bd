"""Reading a run folder: its ``config.yml`` (safely) and its trained pipeline.

A run folder (``OUT/<experiment>/<method>/<timestamp>/``) holds nerfstudio's ``config.yml`` and
``nerfstudio_models/step-N.ckpt`` (read by :mod:`casa_plugin.ns.checkpoint`). This module is the one
reader of the config (the trainer only writes):

* **config.yml is read safely.** nerfstudio's format is YAML with Python tags for its dataclasses;
  nerfstudio reads it with ``yaml.Loader``, which runs any ``!!python/object/apply:os.system``
  a shared run folder carries. :func:`read_config` constructs only the classes a casa run consists of
  (:func:`run_classes`: casa's methods, trainer, datamanagers, dataparser and models, and the host classes
  they are made of), enums, paths and tuples, and refuses every other tag with one line naming the tag,
  its line and the file. A component whose ``_target`` is not its config class's own (nerfstudio's plain
  ``Trainer`` in casa's TrainerConfig) and a setting out of its range are refused too.
* :func:`load_run` builds the trained pipeline (like nerfstudio's ``eval_setup``, but the device is
  chosen here, CPU when CUDA is absent) at the checkpoint's step, so tau and everything that depends
  on it (CALADT's gate) are the trained model's.
* Importing it loads neither torch nor nerfstudio (until a config is read).
"""

from __future__ import annotations

from dataclasses import dataclass, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Dict, Optional, Tuple

import numpy as np

from casa_plugin.ns.checkpoint import (CheckpointError, diverged_message, newest_readable_checkpoint,
                                       non_finite_tensors, step_checkpoint)
from casa_plugin.run_folder import CONFIG_FILE


# ----------------------------------------------------------------------------- config.yml
#: packages whose classes a config.yml may name (modules are imported only under these)
CONFIG_PACKAGES = ("nerfstudio", "casa_plugin")
#: classes outside those packages that nerfstudio's configs name as ``_target`` / ``optimizer``
CONFIG_EXTRA_MODULES = ("torch.optim",)
#: functions (not classes) that nerfstudio's configs name
CONFIG_FUNCTIONS = frozenset({"nerfstudio.data.utils.nerfstudio_collate.nerfstudio_collate"})
#: the path classes a config.yml may hold
PATH_CLASSES = frozenset({"pathlib.PosixPath", "pathlib.WindowsPath", "pathlib.Path", "pathlib.PurePosixPath",
                          "pathlib.PureWindowsPath"})


def _allowed_module(module: str) -> bool:
    top = module.split(".")[0]
    return top in CONFIG_PACKAGES or any(module == m or module.startswith(m + ".") for m in CONFIG_EXTRA_MODULES)


def _config_loader(source: Path):
    """A yaml SafeLoader that also builds the config types a nerfstudio/casa config.yml holds, nothing else."""
    import importlib

    import yaml

    class RefusedTag(CheckpointError):
        pass

    def refuse(node, why: str):
        line = node.start_mark.line + 1 if node.start_mark is not None else "?"
        raise RefusedTag(f"{source}: refused YAML tag '{node.tag.replace('tag:yaml.org,2002:', '!!')}' at line {line} "
                         f"({why}); a run's config.yml may hold only nerfstudio / casa_plugin config classes, enums, "
                         "paths and tuples, and nothing in it is run. Do not load this run folder with nerfstudio's own "
                         "tools either (they would run it)")

    def resolve(node, dotted: str):
        module, _, name = dotted.rpartition(".")
        if not module or not _allowed_module(module):
            refuse(node, f"'{dotted}' is not in {', '.join(CONFIG_PACKAGES + CONFIG_EXTRA_MODULES)}")
        try:
            obj = getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError) as err:
            refuse(node, f"'{dotted}' cannot be found: {err}")
        if not _allowed_module(getattr(obj, "__module__", "") or ""):
            refuse(node, f"'{dotted}' is defined outside {', '.join(CONFIG_PACKAGES + CONFIG_EXTRA_MODULES)}")
        if not _is_run_class(obj):
            refuse(node, f"'{dotted}' is not one of the classes a casa-monosdf / casa-sdf run consists of")
        return obj

    class ConfigLoader(yaml.SafeLoader):
        pass

    def construct_object(loader, suffix, node):
        cls = resolve(node, suffix)
        if not (isinstance(cls, type) and is_dataclass(cls)):
            refuse(node, f"'{suffix}' is not a config dataclass")
        instance = cls.__new__(cls)
        yield instance
        state = loader.construct_mapping(node, deep=True) if isinstance(node, yaml.MappingNode) else {}
        instance.__dict__.update(state)

    def construct_apply(loader, suffix, node):
        args = loader.construct_sequence(node, deep=True) if isinstance(node, yaml.SequenceNode) else None
        if args is None:
            refuse(node, "only positional arguments are accepted")
        if suffix in PATH_CLASSES:
            return Path(*args)
        cls = resolve(node, suffix)
        if not (isinstance(cls, type) and issubclass(cls, Enum)):
            refuse(node, f"'{suffix}' is neither a path nor an enum")
        return cls(*args)

    def construct_name(loader, suffix, node):
        obj = resolve(node, suffix)
        if not isinstance(obj, type) and suffix not in CONFIG_FUNCTIONS:
            refuse(node, f"'{suffix}' is not a class")
        return obj

    def construct_tuple(loader, node):
        return tuple(loader.construct_sequence(node, deep=True))

    def construct_other(loader, suffix, node):
        refuse(node, "not a config type")

    ConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object:", construct_object)
    ConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/object/apply:", construct_apply)
    ConfigLoader.add_multi_constructor("tag:yaml.org,2002:python/name:", construct_name)
    ConfigLoader.add_constructor("tag:yaml.org,2002:python/tuple", construct_tuple)
    ConfigLoader.add_multi_constructor("", construct_other)  # any other tag (python/object/new, module, ...)
    return ConfigLoader


# ----------------------------------------------------------------------------- what a casa run consists of
_RUN_CLASSES: Optional[Tuple[frozenset, Dict[type, frozenset]]] = None


def _collect(value, classes: set, targets: Dict[type, set], seen: set) -> None:
    if id(value) in seen:
        return
    seen.add(id(value))
    if is_dataclass(value) and not isinstance(value, type):
        classes.add(type(value))
        if hasattr(value, "_target"):
            targets.setdefault(type(value), set()).add(value._target)
        for name in vars(value):
            _collect(getattr(value, name), classes, targets, seen)
    elif isinstance(value, dict):
        for item in value.values():
            _collect(item, classes, targets, seen)
    elif isinstance(value, (list, tuple)):
        for item in value:
            _collect(item, classes, targets, seen)
    elif isinstance(value, Enum):
        classes.add(type(value))
    elif isinstance(value, type) or callable(value):
        classes.add(value)


def run_classes() -> Tuple[frozenset, Dict[type, frozenset]]:
    """The classes (and functions) a casa run's config consists of, and each config class's admitted ``_target``
    values: everything the default TrainerConfigs of the casa methods hold (their trainer, pipeline, datamanagers,
    dataparser, models, fields, samplers, optimisers, schedulers, writers and enums). A config.yml that names any
    other class (another dataparser or trainer of nerfstudio's, say) is refused."""
    global _RUN_CLASSES
    if _RUN_CLASSES is None:
        from casa_plugin.ns.method_configs import METHOD_FACTORIES

        classes: set = set()
        targets: Dict[type, set] = {}
        for name, factory in METHOD_FACTORIES.items():
            _collect(factory(name), classes, targets, set())
        _RUN_CLASSES = frozenset(classes), {k: frozenset(v) for k, v in targets.items()}
    return _RUN_CLASSES


def _is_run_class(obj) -> bool:
    try:
        return obj in run_classes()[0]
    except TypeError:  # unhashable
        return False


def foreign_target(config) -> Optional[str]:
    """One line naming the first component of a read config whose ``_target`` is not the one a casa run builds
    for its config class (nerfstudio's plain ``Trainer`` in a TrainerConfig, say), or None."""
    from casa_plugin.ns.settings import config_parts

    admitted = run_classes()[1]
    for where, part in config_parts(config):
        allowed = admitted.get(type(part))
        target = vars(part).get("_target")
        if allowed is not None and "_target" in vars(part) and target not in allowed:
            shown = getattr(target, "__qualname__", repr(target))
            module = getattr(target, "__module__", "")
            return (f"{where or 'the config'} builds {module + '.' if module else ''}{shown}, not casa's "
                    f"{', '.join(sorted(getattr(t, '__qualname__', str(t)) for t in allowed))}")
    return None


def read_config(config_path: Path):
    """A run's ``config.yml`` as a nerfstudio TrainerConfig, read with the safe loader (module docstring).

    Raises:
        CheckpointError: missing, not YAML (truncated, malformed), a refused tag, or not a TrainerConfig.
    """
    import yaml

    from nerfstudio.engine.trainer import TrainerConfig

    config_path = Path(config_path)
    if not config_path.is_file():
        raise CheckpointError(f"{config_path} not found: pass the config.yml that ns-train / casa train wrote")
    try:
        text = config_path.read_text()
        config = yaml.load(text, Loader=_config_loader(config_path))  # noqa: S506 - the loader is a SafeLoader
    except CheckpointError:
        raise
    except RecursionError:
        raise CheckpointError(f"{config_path} is nested too deeply to be a config.yml nerfstudio wrote; restore it "
                              "from the run's copy") from None
    except (yaml.YAMLError, UnicodeDecodeError, OSError) as err:
        where = getattr(err, "problem_mark", None)
        at = f" at line {where.line + 1}" if where is not None else ""
        raise CheckpointError(f"{config_path} cannot be read as a config{at} ({type(err).__name__}: "
                              f"{str(getattr(err, 'problem', None) or err).strip()}): it is truncated or not the "
                              "config.yml nerfstudio wrote; restore it from the run's copy") from None
    if not isinstance(config, TrainerConfig):
        raise CheckpointError(f"{config_path} is not a nerfstudio TrainerConfig (it holds a {type(config).__name__})")
    foreign = foreign_target(config)
    if foreign:
        raise CheckpointError(f"{config_path}: {foreign}; a casa run folder is built only from casa's trainer, "
                              "pipeline, datamanagers, dataparser and models. Do not load this run folder with "
                              "nerfstudio's own tools either")
    from casa_plugin.ns.settings import config_problem

    problem = config_problem(config)
    if problem:
        raise CheckpointError(f"{config_path}: {problem}")
    return config


def load_run_config(run_dir: Path):
    """The TrainerConfig of a run folder, pointed at that folder (wherever the run was started from)."""
    run_dir = Path(run_dir)
    config_path = run_dir / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"{config_path} not found: pass the run folder that holds config.yml and "
                              "nerfstudio_models/")
    config = read_config(config_path)
    # base_dir = output_dir / experiment_name / method_name / timestamp: re-anchor it on run_dir
    config.output_dir = run_dir.parent.parent.parent
    config.experiment_name, config.method_name, config.timestamp = run_dir.parent.parent.name, run_dir.parent.name, \
        run_dir.name
    if config.get_base_dir().resolve() != run_dir.resolve():
        raise CheckpointError(f"{run_dir}: the folder is not laid out as OUTPUT/EXPERIMENT/METHOD/TIMESTAMP")
    return config


# ----------------------------------------------------------------------------- a trained run
@dataclass
class LoadedRun:
    config: object  # nerfstudio TrainerConfig
    pipeline: object  # nerfstudio Pipeline
    step: int
    checkpoint: Path
    max_num_iterations: int

    @property
    def finished(self) -> bool:
        """True when the checkpoint is from the last training step (not a half-trained state)."""
        return self.step >= self.max_num_iterations - 1

    @property
    def field_to_gt(self) -> np.ndarray:
        """4x4 transform from the field frame to the metric GT frame (see casa_plugin.geometry.coordinate_frames)."""
        from casa_plugin.geometry.coordinate_frames import field_to_gt

        outputs = self.pipeline.datamanager.train_dataparser_outputs
        worldtogt = outputs.metadata.get("worldtogt", np.eye(4).tolist())
        return field_to_gt(worldtogt, outputs.dataparser_transform.numpy(), float(outputs.dataparser_scale))


def load_run(config_path: Path, device: Optional[str] = None, step: Optional[int] = None) -> LoadedRun:
    """The run's pipeline with its newest READABLE checkpoint (unreadable newer ones are named in a
    warning on stderr), or with the checkpoint of ``step``. Refused with a CheckpointError: no config,
    a config that is not safe to read, no checkpoint, none readable, no checkpoint of that step, or a
    checkpoint with NaN/Inf parameters (a diverged run)."""
    import torch

    from casa_plugin.dataset.validate import DataFormatError

    config_path = Path(config_path)
    config = read_config(config_path)
    # checkpoints sit next to the config (also when the run folder was moved or cwd differs)
    ckpt_dir = config_path.parent / config.relative_model_dir
    if not ckpt_dir.is_dir():
        ckpt_dir = config.get_checkpoint_dir()
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        if step is None:
            ckpt, state = newest_readable_checkpoint(ckpt_dir, device)
        else:
            ckpt, state = step_checkpoint(ckpt_dir, step, device)
    except (FileNotFoundError, ValueError) as err:
        raise CheckpointError(str(err)) from None
    bad = non_finite_tensors(state["pipeline"])
    if bad:
        raise CheckpointError(diverged_message(ckpt, bad))
    config.machine.device_type = "cuda" if device.startswith("cuda") else "cpu"
    try:
        pipeline = config.pipeline.setup(device=device, test_mode="inference")
    except DataFormatError as err:
        raise CheckpointError(f"the run's dataset: {err}") from None
    pipeline.eval()
    if hasattr(pipeline.model, "set_total_steps"):  # checkpoints written before they carried their total steps
        pipeline.model.set_total_steps(config.max_num_iterations)
    # tau = step / total (CALADT's gate): the pipeline restores both (casa_plugin.ns.pipeline.CasaPipeline)
    pipeline.load_pipeline(state["pipeline"], state["step"])
    return LoadedRun(config=config, pipeline=pipeline, step=int(state["step"]), checkpoint=ckpt,
                     max_num_iterations=int(config.max_num_iterations))

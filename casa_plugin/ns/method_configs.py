"""Method and dataparser specifications registered through nerfstudio's entry points.

``casa-monosdf`` = the baseline with the CASA-SDF paper's recipe as defaults (240k
iterations, 1024 rays from one image, lr warm-up 5k steps to 5e-4 then cosine to 2.5e-5,
lambda_eik 0.05, lambda_d 0.005, lambda_n 0.003). Other recipes (``configs/*.toml``) are
flag sets over these defaults; ``casa train --recipe NAME`` expands them.

Importing this module must stay cheap and must not fail for optional dependencies:
nerfstudio loads every plugin's entry points on every ``ns-train`` call.
"""

from __future__ import annotations

from typing import Optional

import torch

from nerfstudio.configs.base_config import MachineConfig, ViewerConfig
from nerfstudio.engine.optimizers import AdamOptimizerConfig
from nerfstudio.engine.trainer import TrainerConfig
from nerfstudio.pipelines.base_pipeline import VanillaPipelineConfig
from nerfstudio.plugins.types import MethodSpecification

from casa_plugin.ns.data import CasaDataParserConfig
from casa_plugin.ns.datamanager import CasaDataManagerConfig
from casa_plugin.ns.casa_sdf import CasaSDFModelConfig
from casa_plugin.ns.methods import CASA_SDF, MONOSDF
from casa_plugin.ns.model import CasaMonoSDFModelConfig
from casa_plugin.ns.pipeline import CasaPipeline
from casa_plugin.ns.uncertainty_datamanager import CasaUncertaintyDataManagerConfig
from casa_plugin.ns.schedulers import WarmupCosineSchedulerConfig
from casa_plugin.ns.trainer import CasaTrainer
from casa_plugin.ns.settings import install_one_line_errors

# ns-train builds the config inside its own entry point: a casa setting it refuses is printed as one line
install_one_line_errors()

#: the paper's schedule: warm-up to 5e-4 over 5k steps, cosine to 2.5e-5 (= 0.05 x 5e-4) at 240k
PAPER_MAX_STEPS = 240_000


def default_device() -> str:
    """CUDA when present, else CPU (nerfstudio's own default is always 'cuda')."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def monosdf_trainer_config(method_name: str = MONOSDF, model: Optional[CasaMonoSDFModelConfig] = None) -> TrainerConfig:
    """The full TrainerConfig with the paper recipe (the baseline's model unless ``model`` is given)."""
    return TrainerConfig(
        # non-finite checks, atomic checkpoints, resume from the newest readable one (casa_plugin.ns.trainer)
        _target=CasaTrainer,
        method_name=method_name,
        steps_per_eval_image=5000,
        steps_per_eval_batch=5000,
        steps_per_save=10000,
        steps_per_eval_all_images=1_000_000,
        max_num_iterations=PAPER_MAX_STEPS,
        mixed_precision=False,
        machine=MachineConfig(device_type=default_device()),
        pipeline=VanillaPipelineConfig(
            _target=CasaPipeline,  # its DDP wrap also works on CPU (gloo); casa_plugin.ns.pipeline
            datamanager=CasaDataManagerConfig(
                dataparser=CasaDataParserConfig(),
                train_num_rays_per_batch=1024,
                eval_num_rays_per_batch=1024,
            ),
            model=model if model is not None else CasaMonoSDFModelConfig(eval_num_rays_per_chunk=1024),
        ),
        optimizers={
            "fields": {
                "optimizer": AdamOptimizerConfig(lr=5e-4, eps=1e-15),
                "scheduler": WarmupCosineSchedulerConfig(
                    warm_up_end=5000, learning_rate_alpha=0.05, max_steps=PAPER_MAX_STEPS
                ),
            },
        },
        viewer=ViewerConfig(num_rays_per_chunk=1 << 12),
        vis="viewer",
    )


def casa_sdf_trainer_config(method_name: str = CASA_SDF) -> TrainerConfig:
    """casa-sdf: the same recipe as the baseline, with the CASA-SDF model (CALADT + SAUA) and the
    uncertainty datamanager (SAUA's cached maps)."""
    config = monosdf_trainer_config(method_name, model=CasaSDFModelConfig(eval_num_rays_per_chunk=1024))
    base = config.pipeline.datamanager
    config.pipeline.datamanager = CasaUncertaintyDataManagerConfig(
        dataparser=base.dataparser,
        train_num_rays_per_batch=base.train_num_rays_per_batch,
        eval_num_rays_per_batch=base.eval_num_rays_per_batch,
    )
    return config


#: method name -> factory of its default TrainerConfig (one place; the entry points use it too)
METHOD_FACTORIES = {MONOSDF: monosdf_trainer_config, CASA_SDF: casa_sdf_trainer_config}


def method_trainer_config(name: str) -> TrainerConfig:
    """A fresh default TrainerConfig of a registered casa method."""
    return METHOD_FACTORIES[name](name)


casa_monosdf = MethodSpecification(
    config=monosdf_trainer_config(),
    description="CASA-SDF baseline: NeuS + monocular depth/normal priors (MonoSDF recipe), pure PyTorch.",
)

casa_sdf = MethodSpecification(
    config=casa_sdf_trainer_config(),
    description="CASA-SDF: the baseline + CALADT (curvature-aware NeuS sharpness) + SAUA (prior annealing).",
)

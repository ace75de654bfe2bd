!!python/object:nerfstudio.engine.trainer.TrainerConfig
_target: !!python/name:casa_plugin.ns.trainer.CasaTrainer ''
data: null
experiment_name: legacy
gradient_accumulation_steps: {}
load_checkpoint: null
load_config: null
load_dir: null
load_scheduler: true
load_step: null
log_gradients: false
logging: !!python/object:nerfstudio.configs.base_config.LoggingConfig
  local_writer: !!python/object:nerfstudio.configs.base_config.LocalWriterConfig
    _target: !!python/name:nerfstudio.utils.writer.LocalWriter ''
    enable: true
    max_log_size: 10
    stats_to_track: !!python/tuple
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Train Iter (time)
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Train Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Test PSNR
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Vis Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - Test Rays / Sec
    - !!python/object/apply:nerfstudio.utils.writer.EventName
      - ETA (time)
  max_buffer_size: 20
  profiler: basic
  relative_log_dir: !!python/object/apply:pathlib.PosixPath []
  steps_per_log: 10
machine: !!python/object:nerfstudio.configs.base_config.MachineConfig
  device_type: cpu
  dist_url: auto
  machine_rank: 0
  num_devices: 1
  num_machines: 1
  seed: 42
max_num_iterations: 2
method_name: casa-sdf
mixed_precision: false
optimizers:
  fields:
    optimizer: !!python/object:nerfstudio.engine.optimizers.AdamOptimizerConfig
      _target: !!python/name:torch.optim.adam.Adam ''
      eps: 1.0e-15
      lr: 0.005
      max_norm: null
      weight_decay: 0
    scheduler: !!python/object:casa_plugin.ns.schedulers.WarmupCosineSchedulerConfig
      _target: !!python/name:casa_plugin.ns.schedulers.WarmupCosineScheduler ''
      learning_rate_alpha: 0.05
      max_steps: 2
      warm_up_end: 1
output_dir: !!python/object/apply:pathlib.PosixPath
- outputs
pipeline: !!python/object:nerfstudio.pipelines.base_pipeline.VanillaPipelineConfig
  _target: !!python/name:casa_plugin.ns.pipeline.CasaPipeline ''
  datamanager: !!python/object:casa_plugin.ns.uncertainty.CasaUncertaintyDataManagerConfig
    _target: !!python/name:casa_plugin.ns.uncertainty.CasaUncertaintyDataManager ''
    camera_optimizer: null
    camera_res_scale_factor: 1.0
    collate_fn: !!python/name:nerfstudio.data.utils.nerfstudio_collate.nerfstudio_collate ''
    data: !!python/object/apply:pathlib.PosixPath
    - scene
    dataparser: !!python/object:casa_plugin.ns.data.CasaDataParserConfig
      _target: !!python/name:casa_plugin.ns.data.CasaDataParser ''
      allow_external_paths: false
      data: !!python/object/apply:pathlib.PosixPath
      - data
      - casa-room
      eval_every: 8
      include_mono_prior: true
      include_prior_mask: true
      include_sensor_depth: true
      scale_factor: 1.0
    eval_image_indices: !!python/tuple
    - 0
    eval_num_images_to_sample_from: -1
    eval_num_rays_per_batch: 512
    eval_num_times_to_repeat_images: -1
    images_on_gpu: false
    masks_on_gpu: false
    patch_size: 1
    pixel_sampler: !!python/object:casa_plugin.ns.data.SingleImagePixelSamplerConfig
      _target: !!python/name:casa_plugin.ns.data.SingleImagePixelSampler ''
      fisheye_crop_radius: null
      ignore_mask: false
      is_equirectangular: false
      keep_full_image: false
      max_num_iterations: 100
      num_rays_per_batch: 4096
      rejection_sample_mask: true
    train_num_images_to_sample_from: -1
    train_num_rays_per_batch: 32
    train_num_times_to_repeat_images: -1
    uncertainty: auto
    uncertainty_dir: null
  model: !!python/object:casa_plugin.ns.casa_sdf.CasaSDFModelConfig
    _target: !!python/name:casa_plugin.ns.casa_sdf.CasaSDFModel ''
    background_color: black
    background_model: none
    base_variance: 64
    caladt: !!python/object:casa_plugin.ns.caladt.CaladtConfig
      alpha_h: 2.0
      band_m: 0.05
      delta_rel: 0.01
      lambda_h: 1.0
      lattice_refresh: 500
      lattice_resolution: 64
      radius: null
      signal: curvature
      tau_0: 0.2
      tau_1: 0.5
      xi_constant: 0.0
      xi_points: per-sample
    collider_params:
      far_plane: 6.0
      near_plane: 2.0
    cos_anneal_end: 1000
    depth_loss: scale-shift
    eikonal_loss_mult: 0.05
    enable_collider: true
    eval_num_rays_per_chunk: 2048
    far_plane: 4.0
    far_plane_bg: 1000.0
    fg_mask_loss_mult: 0.01
    loss_coefficients:
      rgb_loss_coarse: 1.0
      rgb_loss_fine: 1.0
    lpips_alexnet_weights: null
    mono_depth_loss_mult: 0.1
    mono_normal_loss_mult: 0.05
    near_plane: 0.05
    normal_loss: l1-cos
    num_samples: 8
    num_samples_importance: 8
    num_samples_outside: 32
    num_up_sample_steps: 2
    overwrite_near_far_plane: false
    periodic_tvl_mult: 0.0
    perturb: true
    prompt: null
    saua: !!python/object:casa_plugin.ns.casa_sdf.SauaConfig
      eps: 0.001
      eta: 4.0
      histogram_every: 500
      lambda_base: 0.1
      schedule: uniform
      sources: both
      threshold: 0.5
    sdf_field: !!python/object:casa_plugin.ns.caladt.CaladtSDFFieldConfig
      _target: !!python/name:casa_plugin.ns.caladt.CaladtSDFField ''
      appearance_embedding_dim: 32
      base_res: 8
      beta_init: 0.3
      bias: 0.9
      divide_factor: 2.0
      encoding_type: hash
      features_per_level: 2
      geo_feat_dim: 8
      geometric_init: true
      grid_implementation: torch
      hidden_dim: 16
      hidden_dim_color: 16
      inside_outside: true
      log2_hashmap_size: 8
      max_res: 32
      num_layers: 2
      num_layers_color: 2
      num_levels: 2
      smoothstep: true
      use_appearance_embedding: false
      use_grid_feature: true
      use_hash: true
      weight_norm: true
    sensor_depth_loss_mult: 0.0
    use_average_appearance_embedding: false
project_name: nerfstudio-project
prompt: null
relative_model_dir: !!python/object/apply:pathlib.PosixPath
- nerfstudio_models
save_only_latest_checkpoint: true
start_paused: false
steps_per_eval_all_images: 100000
steps_per_eval_batch: 100000
steps_per_eval_image: 100000
steps_per_save: 2
timestamp: run
use_grad_scaler: false
viewer: !!python/object:nerfstudio.configs.base_config.ViewerConfig
  camera_frustum_scale: 0.1
  default_composite_depth: true
  image_format: jpeg
  jpeg_quality: 75
  make_share_url: false
  max_num_display_images: 512
  num_rays_per_chunk: 4096
  quit_on_train_completion: false
  relative_log_filename: viewer_log_filename.txt
  websocket_host: 0.0.0.0
  websocket_port: null
  websocket_port_default: 7007
vis: tensorboard

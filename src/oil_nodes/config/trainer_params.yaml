# Parameters of the trainer executable:
#   ros2 run oil_nodes trainer --ros-args --params-file config/trainer_params.yaml
# Everything under `config:` is the algorithm's hyperparameters (the Config
# dataclass of oil_nodes/learn/<algorithm>.py; unknown names are refused).
trainer:
  ros__parameters:
    dataset: data/reacher_mixed.oilds
    algorithm: dwbc          # bc | bc_expert | bc_topk | coil | dwbc | bcnd
    output: policies/reacher_dwbc.safetensors
    seed: 0
    device: cpu              # cpu | cuda | auto
    checkpoint_every: 500    # steps between resumable checkpoints (0: none); rerun a killed job with -p resume_from:=auto
    config:
      steps: 2000            # a first try; the algorithm's default is 10000
      alpha: 7.5
      eta: 0.5

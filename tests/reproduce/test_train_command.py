"""The ``lerobot-train`` command line of the study stages: draccus argument syntax, and LeRobot's multi-GPU
path (``accelerate launch --multi_gpu``) exactly when a CUDA run sees several GPUs."""

from pathlib import Path

from lerobot_safety.reproduce.train import cli_arg, train_command


def test_cli_args_use_draccus_syntax():
    assert cli_arg("policy.use_tactile", False) == "--policy.use_tactile=false"
    assert cli_arg("policy.init_from", None) == "--policy.init_from=null"
    assert cli_arg("policy.down_dims", [16, 32]) == "--policy.down_dims=[16,32]"
    assert cli_arg("steps", 600) == "--steps=600"


def test_multi_gpu_goes_through_accelerate_launch_only_on_cuda_with_several_gpus():
    cpu = {"policy.device": "cpu", "seed": 0}
    plain = train_command("cfg.json", "out", cpu, 10, gpus=4)
    assert Path(plain[0]).name == "lerobot-train"
    assert plain[1:] == ["--config_path=cfg.json", "--output_dir=out", "--steps=10", "--policy.device=cpu", "--seed=0"]
    cuda = {"policy.device": "cuda", "seed": 0}
    assert Path(train_command("cfg.json", "out", cuda, 10, gpus=1)[0]).name == "lerobot-train"
    multi = train_command("cfg.json", "out", cuda, 10, gpus=4)
    assert Path(multi[0]).name == "accelerate"
    assert multi[1:4] == ["launch", "--multi_gpu", "--num_processes=4"]
    assert Path(multi[4]).name == "lerobot-train" and multi[5:] == plain[1:4] + ["--policy.device=cuda", "--seed=0"]

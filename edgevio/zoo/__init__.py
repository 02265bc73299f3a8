"""edgevio's model zoo: the models of the seed papers (shared/seeds/), paper and MCU sizes.

    from edgevio import zoo
    zoo.names()                      # every registered model
    model = zoo.get("seed000_csa_mcu")
    zoo.describe("seed000_csa")      # params, bytes, I/O shapes, the paper's own figures

`deploy=True` entries export to graphs of NPU-legal ops only (see edgevio.export).
"""

from __future__ import annotations

from edgevio.zoo import seed000, seed001, seed002, seed003, seed004
from edgevio.zoo.registry import ZooEntry, describe, entry, get, model_stats, names, register

__all__ = ["ZooEntry", "describe", "entry", "get", "model_stats", "names", "register"]

_S000 = "Seed 000 (Barone et al.), CSA transformer event-camera VIO"
_PAPER_000 = {"float_weights_kib": 468, "int8_weights_kib": 120.61,
              "source": "Table IV (~468 KiB float32, 120.61 KiB int8), Table V best config"}

register("seed000_csa", seed000.Seed000VIO, kwargs={}, seed="000", deploy=True, task="pose7",
         summary=_S000 + ", Table V best config (1 CSA block, emb 32, ff 136, MLP 128-96-128-256-128-32-96).",
         paper=_PAPER_000)
register("seed000_csa_mcu", seed000.Seed000VIO, kwargs=dict(seed000.MCU_KWARGS), seed="000",
         deploy=True, task="pose7", summary=_S000 + ", MCU variant (narrow head) that trains in minutes on CPU.")
register("seed000_softmax", seed000.Seed000VIO, kwargs={"attention": "softmax"}, seed="000", task="pose7",
         summary=_S000 + ", same model with standard softmax attention (input of the rewrite path).")
register("seed000_softmax_mcu", seed000.Seed000VIO, kwargs=dict(seed000.MCU_KWARGS, attention="softmax"),
         seed="000", task="pose7", summary=_S000 + ", MCU variant with softmax attention.")

_S001 = "Seed 001, visual-selective VIO: CBAM visual encoder, Conv1d IMU encoder, 2-layer GRU, decision module"
register("seed001_vsvio", seed001.VisualSelectiveVIO, kwargs={}, seed="001",
         summary=_S001 + ", paper size (256x512 image pairs, GRU 1024).",
         paper={"params": 44728732, "source": "Table 1, 'Ours' (44.728732M)"})
register("seed001_vsvio_mcu", seed001.VisualSelectiveVIO, kwargs=dict(seed001.MCU_KWARGS), seed="001",
         summary=_S001 + ", MCU scale (64x128 image pairs, GRU 64).")

_S002 = "Seed 002 (Mane et al.)"
register("seed002_io", seed002.InertialOdometry, kwargs={}, seed="002", task="io6",
         summary=_S002 + " IO: Conv1d k(5,5,3) -> LSTM 2x64 -> FC 32 -> 6.")
register("seed002_vo", seed002.VisualOdometry, kwargs={}, seed="002",
         summary=_S002 + " VO: conv 32..512 + BN/ReLU/maxpool -> LSTM -> 6 per frame.")
register("seed002_vio", seed002.VisualInertialOdometry, kwargs={}, seed="002",
         summary=_S002 + " VIO: visual (64..512, FC 256, 6) + inertial encoders -> 64-unit fusion -> 6.")

_S003 = "Seed 003 DC-DOES: two views side by side -> backbone -> roll and pitch FC heads"
register("seed003_resnet18", seed003.DCDOES, kwargs={"backbone": "resnet18"}, seed="003", task="rollpitch",
         summary=_S003 + ", ResNet18 backbone at 224x(2x224).",
         paper={"params": "11M", "roll_mae_deg": 1.70, "pitch_mae_deg": 1.21, "source": "Table 2 (TP = 11M)"})
register("seed003_mobilenetv3", seed003.DCDOES, kwargs={"backbone": "mobilenetv3_small"}, seed="003", task="rollpitch",
         summary=_S003 + ", MobileNetV3-small backbone at 224x(2x224).")
register("seed003_mobilenetv3_large", seed003.DCDOES, kwargs={"backbone": "mobilenetv3_large"}, seed="003", task="rollpitch",
         summary=_S003 + ", MobileNetV3-large backbone (the paper's 'MobileNet', TP = 4M).",
         paper={"params": "4M", "roll_mae_deg": 1.80, "pitch_mae_deg": 1.38, "source": "Table 2 (TP = 4M)"})
register("seed003_mcu", seed003.DCDOES, kwargs={"backbone": "mobilenetv3_small", "image_hw": (64, 64),
                                                 "width_mult": 0.5}, seed="003", task="rollpitch",
         summary=_S003 + ", MCU variant: MobileNetV3-small x0.5 on 64x(2x64).")

_S004 = "Seed 004 (RBE/CS549 project 4)"
register("seed004_vo_resnet", seed004.VOResNet, kwargs={}, seed="004",
         summary=_S004 + " VO_ResNet: residual CNN on image pairs + previous pose -> p, q.")
register("seed004_io_lstm", seed004.DroneLSTM, kwargs={}, seed="004", task="io7",
         summary=_S004 + " DroneLSTM: 2-layer LSTM on IMU -> position and orientation branches.")
register("seed004_vio", seed004.VIONet, kwargs={}, seed="004",
         summary=_S004 + " VIO Net: ResNet visual + LSTM inertial features fused -> p, q.")

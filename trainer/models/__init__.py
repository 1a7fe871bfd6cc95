"""The DeepVIO networks (paper Sec. III-B to III-D): CNN-Flow, LSTM-IMU, FC-Fusion and the full model."""

from trainer.models.cnn_flow import CNNFlow, resize_flow
from trainer.models.deepvio import DeepVIO, ModelConfig, StatusUpdateConfig, status_cost, update_status
from trainer.models.fc_fusion import FCFusion
from trainer.models.lstm_imu import LSTMIMU

__all__ = [
    "CNNFlow",
    "DeepVIO",
    "FCFusion",
    "LSTMIMU",
    "ModelConfig",
    "StatusUpdateConfig",
    "resize_flow",
    "status_cost",
    "update_status",
]

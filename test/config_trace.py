"""Test helper: trace which schema keys the code reads (test_config_keys.py, test/ros)."""

import sys

import hd2reg_ros.config as config_module
from hd2reg_ros.config import (AcceptanceConfig, FpfhConfig, HD2RegConfig, NodeConfig, OdometryConfig,
                               PreprocessConfig, RegistrationConfig)

SECTIONS = {"preprocess": PreprocessConfig, "registration": RegistrationConfig, "fpfh": FpfhConfig,
            "hd2reg": HD2RegConfig, "acceptance": AcceptanceConfig, "odometry": OdometryConfig, "node": NodeConfig}


def trace_reads(monkeypatch) -> set[str]:
    """Record ``group.key`` for every attribute read of a schema field from now on, except the schema module's
    own generic walks (``flatten`` reads every field, which would make every key look used)."""
    reads: set[str] = set()
    schema_file = config_module.__file__
    for group, cls in SECTIONS.items():
        fields = frozenset(cls.model_fields)

        def getattribute(self, name, _group=group, _fields=fields):
            if name in _fields and sys._getframe(1).f_code.co_filename != schema_file:
                reads.add(f"{_group}.{name}")
            return object.__getattribute__(self, name)

        monkeypatch.setattr(cls, "__getattribute__", getattribute)
    return reads

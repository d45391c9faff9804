"""The installation is usable: the pinned torch/torchrl pair loads torchrl's compiled extension."""

import torch


def test_torch_is_2_14_and_torchrl_extension_loads():
    import torchrl
    import torchrl._torchrl  # noqa: F401  (the prioritized replay samplers need it)

    assert torch.__version__.startswith("2.14"), torch.__version__
    assert torchrl.__version__.startswith("0.14")


def test_package_exposes_its_layers():
    import rtg

    assert rtg.sim.Simulator and rtg.linalg.block_tridiag_solve and rtg.__version__

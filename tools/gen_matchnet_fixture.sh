#!/bin/sh
# The PyTorch parity fixture of the matching networks: test_matchnet exports its small pair and
# parameters, tools/match_models.py computes the losses, outputs and gradients with PyTorch.
#   sh tools/gen_matchnet_fixture.sh      (from the repository root; needs python3-torch)
set -e
make -s build/tests/test_matchnet
build/tests/test_matchnet --export tests/fixtures/matchnet_pair.safetensors
/usr/bin/python3 tools/match_models.py fixture tests/fixtures/matchnet_pair.safetensors tests/fixtures/matchnet_torch.safetensors

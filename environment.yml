# conda env create -f environment.yml && conda activate lego
# torch comes from pip with the version the Makefile uses: the CPU-only 2.13.0.
# On a machine without a local CPU wheel, pip may fetch a larger build instead.
# Real CLIP needs torch==2.14.1 with torchvision==0.29.1 and the `clip` extra
# (make clip-test builds that environment in .venv-clip).
name: lego
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -e .[test,lab,photo]

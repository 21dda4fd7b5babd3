# conda env create -f environment.yml && conda activate lego
# torch comes from pip with the version the Makefile uses; on a machine
# without a local CPU wheel, pip may fetch a larger CUDA build instead.
name: lego
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.14.1
      - torchvision==0.29.1
      - -e .[test,clip,lab]

# Software of every rule (used with `snakemake --sdm conda`; without it the jobs run in the
# interpreter that runs Snakemake, e.g. the .venv the Makefile creates). The yopo package itself
# is imported from the working directory (the repository root).
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch>=2.4,<2.15
      - numpy>=1.24
      - scipy>=1.10
      - opencv-python-headless>=4.8
      - pyyaml>=6.0
      - tqdm>=4.60
      - jsonschema>=4.0

site_name: trajhf-rl
site_description: RLHF finetuning of diffusion trajectory planners toward human driving styles, on TorchRL
repo_url: https://github.com/trajhf-rl/trajhf-rl
docs_dir: docs
site_dir: build/site
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
exclude_docs: |
  results/records/
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: info
nav:
  - Home: index.md
  - Concepts:
      - The method in brief: method.md
      - The diffusion planner: planner.md
      - The denoising MDP and DPGRPO: dpgrpo.md
      - Objectives: objectives.md
      - Preference data and the reward model: reward_model.md
      - Scene data: data.md
      - Closed-loop evaluation: closed_loop.md
      - Safety terms: safety.md
  - How-tos:
      - Recipes for common tasks: howto.md
      - Run the pipeline: pipeline.md
      - GPU, DDP and parallel collection: distributed.md
      - Label with humans: labeling.md
      - Security: security.md
  - API reference: api.md
  - Results log:
      - Overview: results/index.md
      - The main job: results/main_job.md
      - Behaviour kept through the redesign: results/redesign_check.md
      - "Does RL earn its place? (generated)": results/anchored.md
      - "Does RL earn its place? (NGSIM)": results/anchored_ngsim.md
      - "DPGRPO ablations over seeds": results/ablations.md
      - "A style that survives closed loop": results/closed_loop_styles.md
      - Experiment tables: results/experiment.md
      - "Notes: closed loop": results/closed_loop.md
      - "Notes: DPGRPO": results/dpgrpo.md
      - "Notes: objectives": results/objectives.md
      - "Notes: safety": results/safety.md
      - "Notes: reward models": results/reward_model.md
      - "Notes: planner": results/planner.md
      - "Notes: scene data": results/data.md
      - "Notes: pipeline run times": results/pipeline.md
      - "Notes: labeling tool under load": results/labeling.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            filters: ["!^_"]
            docstring_options:
              warn_missing_types: false
              warn_unknown_params: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true

# The action-finetuning set for configs/stage3_lapa_recipe.yaml: robot trajectories in the BridgeData V2
# raw layout (<scene>/<task>/<date>/raw/traj_group*/traj*/images0 + policy_out.pkl + lang.txt), one row
# per timestep. Stage 3 reads only O_t (frame_t), the instruction and the action at t, so the frame
# interval is 1 and every start is kept (pairs.per_clip: all): a trajectory of T frames has T - 1
# actions and gives T - 1 rows, every timestep that has an action, as LAPA's finetuning JSON has one
# row per step (its README's "episode_0/step_0" rows). frame_tk (O_{t+1}) is stored too and unused.
# For the SIMPLER setup (the paper's Appendix: 25 successful rollouts per task x 4 WidowX tasks = 100
# trajectories), write the 100 rollouts in this layout first; no config key picks trajectories per task.
#   ray job submit --working-dir . -- python jobs/prepare.py -c configs/prepare_finetune.yaml \
#       dataset.root=/data/simpler_rollouts/raw
dataset:
  format: bridge
  root: /data/simpler_rollouts/raw
pairs:
  interval: 1
  per_clip: all
  size: 256  # LAPA's finetuning images are 256x256 (latent_pretraining/data.py: A.Resize(256, 256))
  frame_format: jpeg
decode:
  clips_per_task: 8
labeling:
  # Classes are not used by stage 3, but prepare labels every clip: keep every instruction's own class
  # (no merging into "uncertain"). The four SIMPLER instructions all label (put/onto, stack/onto, put/into).
  min_class_count: 1
output:
  dir: /data/conla/prepare/finetune

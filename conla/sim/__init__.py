"""Closed-loop evaluation in ManiSkill3 (``conla simulate``) and finetuning data from its motion
planners (``conla sim-demos``). The simulator is the optional extra ``.[sim]``; nothing here imports
it at module level, so the rest of the package works without it."""

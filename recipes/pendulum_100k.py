"""A pendulum model on the swing-up benchmark's data budget: at most 100 k environment steps.

dm-control's swing-up is compared at 100 k environment (physics) steps of data (DreamerV3 352,
DrQ-v2 235, SAC 99 of 1000). One control step here is 3 physics steps, so the budget is
33 k control steps: 1040 episodes of 32 frames (31 controls each) are 96 720 physics steps.
The shipped ``pendulum`` model was trained on 666 k. The episodes cover what the swing-up
needs in one collection: 40 % start near upright inside the recoverable set (balance), 30 %
approach upright with about its energy (``swing_share``: the swing-up's arrival), the rest
uniform; the exploration torque is stage 3's (std 2 N m, most draws at the bounds). Training
mirrors each window at random (``train.mirror``: the pendulum is mirror-symmetric, and the
mirrored window costs no environment step). Otherwise ``pendulum_cpu``'s model and settings.

    lgssm collect pendulum --episodes 1040 --frames 32 --seed 9000000 --option image_size=32 \\
        --option upright_share=0.4 --option swing_share=0.3 --option exploration_std=2.0 --out DATA
    lgssm train pendulum_100k --data DATA --out logs/pendulum_100k
"""
import dataclasses

from lgssm_ppl.recipes.pendulum_cpu import CONFIG as _CPU

CONFIG = dataclasses.replace(
    _CPU,
    name="pendulum_100k",
    data=dataclasses.replace(_CPU.data, episodes=1040, collect_seed=9_000_000),
    train=dataclasses.replace(_CPU.train, mirror=True, lr_schedule="cosine", lr=1e-3,
                              lr_final=3e-5, max_steps=24_000, max_time_s=4800.0),
)

"""The closed-loop control settings of section III-C / IV-B, torch-free so that the command line
can show them without importing the controller."""

__all__ = ["COSTS", "DEFAULT_COST", "DEFAULT_STEPS", "DEFAULT_HORIZON", "DEFAULT_GOAL_FRAMES",
           "DEFAULT_CLASSES", "DEFAULT_MAX_ITERS"]

# MPC cost spaces of MPCPolicy
# ("measurement_per_step": the model's predicted measurement C_k z_k along the plan against the
# goal image's measurement; a swing-up has to pass through measurements far from the goal's,
# which a fixed C_g weighs wrongly, see MPCPolicy)
# ("image": the blurred decoded frame against the blurred goal frame, lgssm_ppl.image_cost: a
# distance that keeps growing with the distance from the goal where the measurement's folds)
COSTS = ("latent", "measurement", "measurement_per_step", "image")
# The default weighs the measurement a = C_g z rather than z itself: a learned latent has
# directions the images do not determine (filtering 3 or 10 static goal frames of a one-hour
# UR10 model leaves z differing by up to 12 units there), and Q_mpc = I on z then steers the
# arm to chase them. "latent" is eq. 14 literally.
DEFAULT_COST = "measurement"

# Section IV-B: 24 control steps of 0.5 s, horizon 9, Q_mpc = R_mpc = I.
DEFAULT_STEPS = 24
DEFAULT_HORIZON = 9
# Safety cap on the line-search re-linearisation (MPCConfig.line_search): on a 5800-step
# ur10_cpu model every plan converged within it (the damped iteration to 10 rounds: none did).
DEFAULT_MAX_ITERS = 30
# Goal window: one rendered goal image repeated, filtered with zero controls (section III-C
# allows T_g > 1). It must be long enough for the filter to settle: when the arm rests at the
# goal for the rest of an episode, the filtered latent converges to the stationary mean of
# that image, and a goal latent filtered from fewer frames differs from it, so the controller
# steers the arm away until the two match. Measured on the one-hour UR10 model (clean images,
# 6 starts): 3 frames gave median tracking cost 0.91 and a creep to 0.19 rad after reaching
# the goal; 10 frames 0.46 / 0.10 rad; 25 frames 0.44 / 0.02 rad; 50 and 100 frames 0.47 /
# 0.06 rad.
DEFAULT_GOAL_FRAMES = 25
# Occlusion classes (N_o occurrences of D frames) of the experiment: section IV-B varies both
# without listing the values; these span single short to repeated longer occlusions.
DEFAULT_CLASSES = ((1, 1), (1, 2), (2, 1), (2, 2), (3, 2))

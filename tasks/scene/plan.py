"""One episode's scene perturbation: its drawn schedule, applied frame by frame as the task
renders (closed loop, as :class:`lgssm_ppl.tasks.corruptions.CorruptionPlan`).

:meth:`ScenePlan.apply` gets the task's own frame of the current instant (the clean one) and
returns the perturbed frame of the same instant, rendered from the task's data by a
:class:`~lgssm_ppl.tasks.scene.view.SceneRenderer`; the task's data and model are only read, so
the physics are the unperturbed run's. Each perturbed frame's label records the frame's
settings (what was perturbed) and how much of the system it changed: ``system_pixels``, the
pixels MuJoCo's segmentation gives the system in the clean view, and the shares of them whose
gray level changed at all (``system_changed_fraction``) and by at least
:data:`VISIBLE_LEVEL` levels (``system_visible_fraction``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["ScenePlan", "VISIBLE_LEVEL"]

VISIBLE_LEVEL = 16
"""Gray levels (of 255) a pixel must change by to count as visibly changed (6 %)."""


class ScenePlan:
    """The drawn perturbation of one episode on one task (made by
    :meth:`lgssm_ppl.tasks.corruptions.Corruption.plan` with ``task=``).

    Attributes:
        corruption: the spec it was drawn from.
        labels: per frame ``{"kind": "none" | kind, "occurrence": i or -1, "rect": None}``;
            a perturbed frame's label gains ``"scene"`` (its settings) and the system's pixel
            counts once :meth:`apply` has rendered it.
    """

    def __init__(self, corruption, perturbation, params: dict, occurrences: list,
                 n_frames: int, seed: int, task):
        import mujoco

        from lgssm_ppl.tasks.scene.kinds import Context
        from lgssm_ppl.tasks.scene.view import scene_renderer

        self.corruption = corruption
        self._kind, self._p, self._seed = perturbation, params, seed
        try:
            view = task.scene(perturbation.additions())
        except ValueError as err:
            raise ValueError(f"--corrupt kind={perturbation.name}: {err}") from None
        perturbation.require(view, params)
        self._view = view
        self._renderer = scene_renderer(view, task.image_shape[-1])
        self._ctx = Context(view, self._renderer.camera_pose())
        self.labels = [{"kind": "none", "occurrence": -1, "rect": None} for _ in range(n_frames)]
        self._occ = []
        for i, (start, duration) in enumerate(occurrences):
            rng = np.random.default_rng((seed, i))
            self._occ.append((start, duration, perturbation.occurrence(params, self._ctx, rng)))
            for k in range(start, min(start + duration, n_frames)):
                self.labels[k] = {"kind": perturbation.name, "occurrence": i, "rect": None}
        self._before = mujoco.MjData(view.model) if perturbation.blur else None
        self._scratch = mujoco.MjData(view.model) if perturbation.blur else None
        self._stepped = False

    @property
    def corrupted(self) -> np.ndarray:
        """bool ``(T,)``: which frames the plan perturbs."""
        return np.array([lab["kind"] != "none" for lab in self.labels])

    def before_step(self) -> None:
        """Call just before the task steps: motion blur keeps the state it steps from."""
        if self._before is not None:
            import mujoco

            mujoco.mj_copyData(self._before, self._view.model, self._view.data)
            self._stepped = True

    def apply(self, k: int, image: np.ndarray) -> np.ndarray:
        """Frame ``k`` as the camera sees it, uint8 ``(H, W)``, given the task's own frame
        ``image`` of the current instant (returned as a copy where nothing is scheduled)."""
        image = np.asarray(image)
        if not 0 <= k < len(self.labels):
            raise ValueError(f"frame {k} is outside this plan's {len(self.labels)} frames")
        label = self.labels[k]
        if label["kind"] == "none":
            return image.copy()
        start, duration, occ = self._occ[label["occurrence"]]
        rng = np.random.default_rng((self._seed, label["occurrence"], k))
        settings = self._kind.frame(self._p, self._ctx, occ, k - start, duration, rng)
        edit = lambda scene: self._kind.edit(self._p, self._ctx, settings, scene)  # noqa: E731
        if self._kind.blur:
            gray, settings["rendered_steps"] = self._blurred(edit, settings)
        else:
            gray = self._renderer.render(self._view.data, edit)
        gray = self._kind.image(self._p, settings, gray, rng)
        out = np.rint(np.clip(gray, 0.0, 255.0)).astype(np.uint8)
        mask = self._renderer.system_mask(self._view.data)
        diff = np.abs(out.astype(np.int16) - image.astype(np.int16))[mask]
        n = int(mask.sum())
        label.update(scene=settings, system_pixels=n,
                     system_changed_fraction=float((diff > 0).mean()) if n else 0.0,
                     system_visible_fraction=float((diff >= VISIBLE_LEVEL).mean()) if n else 0.0)
        return out

    def _blurred(self, edit, settings: dict) -> tuple[np.ndarray, list[int]]:
        """Mean of renders over the shutter: the physics steps of the last control step
        re-simulated from the state before it, the last being the task's own data."""
        import mujoco

        view, model = self._view, self._view.model
        if not self._stepped:
            raise ValueError("motion_blur needs the state before each step: call the plan's "
                             "before_step() just before task.step(u)")
        S = int(view.substeps)
        exposure, samples = settings["exposure"], settings["samples"]
        steps = sorted({int(round(j)) for j in np.linspace(S * (1.0 - exposure), S, samples)})
        scratch = self._scratch
        mujoco.mj_copyData(scratch, model, self._before)
        scratch.ctrl[:] = view.data.ctrl
        frames = []
        for j in range(S + 1):
            if j in steps and j < S:
                mujoco.mj_kinematics(model, scratch)
                mujoco.mj_camlight(model, scratch)
                frames.append(self._renderer.render(scratch, edit).astype(np.float64))
            if j < S:
                mujoco.mj_step(model, scratch)
        if not (np.array_equal(scratch.qpos, view.data.qpos)
                and np.array_equal(scratch.qvel, view.data.qvel)):
            raise RuntimeError(f"task {view.task!r}: re-simulating its last step from the state "
                               "before it does not reach its state; motion_blur needs a step "
                               "that sets data.ctrl and calls mj_step substeps times")
        frames.append(self._renderer.render(view.data, edit).astype(np.float64))
        return np.mean(frames, axis=0), steps

    def close(self) -> None:
        """Nothing to release: the renderer serves the model's next episodes
        (:func:`~lgssm_ppl.tasks.scene.view.scene_renderer`)."""

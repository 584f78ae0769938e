"""Perturbations rendered by MuJoCo in a task's own scene (occluders, lights, camera shake,
distractors, textures, motion blur, sensor noise), as corruption kinds of
:mod:`lgssm_ppl.tasks.corruptions`.

- :mod:`~lgssm_ppl.tasks.scene.view`: what a MuJoCo task shows of its scene
  (:class:`~lgssm_ppl.tasks.scene.view.SceneView`), the additions compiled into its model and
  the renderer that draws a perturbed frame beside the task's own.
- :mod:`~lgssm_ppl.tasks.scene.kinds`: the perturbation plugins and their parameters.
- :mod:`~lgssm_ppl.tasks.scene.plan`: one episode's drawn schedule, applied frame by frame.
"""

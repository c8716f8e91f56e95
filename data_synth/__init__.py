"""Synthetic capture directories: a scene photographed through the measurement model.

Public surface:
    :func:`load_plan`, :func:`load_default_plan`, :func:`plan_from_dict`,
    :class:`CapturePlan`, :class:`PlanError` (capture plans, docs/capture.md);
    :func:`prepare` (check a scene against a plan) and :func:`write_capture`
    (write DNG frames, capture.json and truth.json atomically).

Example::

    from formats.scene_file import load_scene
    import data_synth

    scene, _ = load_scene("scene.json")
    plan, plan_json = data_synth.load_plan("plan.json")
    setup = data_synth.prepare(scene, plan)
    data_synth.write_capture("capture", setup, seed=0, plan_data=plan_json)
"""

from data_synth.capture import Setup, prepare, write_capture
from data_synth.plan import CapturePlan, PlanError, load_default_plan, load_plan, plan_from_dict

__all__ = ["CapturePlan", "PlanError", "Setup", "load_default_plan", "load_plan", "plan_from_dict", "prepare",
           "write_capture"]

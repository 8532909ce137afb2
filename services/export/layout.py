"""The Foxglove layout for hyloc's channels (those of `hyloc export foxglove` and the `hyloc foxglove` bridge),
built with foxglove-sdk's layout types; `hyloc export layout` writes it (the repo ships foxglove/hyloc_layout.json).

3D panel (fixed frame `map`, following `base_link`): the NDT map, the scan, the particles, the estimate (red),
the ground truth (green) and the GP seed (orange) with its covariance; both transform trees. Beside it: the BEV
image and the log (mcl status changes, replay status)."""

from __future__ import annotations

import json

import foxglove.layouts as fl

from common import topics
from common.foxglove_channels import TOPIC_MAP, FoxgloveConverter


def layout(robot: str = topics.DEFAULT_ROBOT) -> fl.Layout:
    c = FoxgloveConverter(robot=robot)
    three_d = fl.ThreeDeePanel(title="hyloc: map, scan, particles, poses", config=fl.ThreeDeeConfig(
        fixed_frame="map", follow_tf="base_link", follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=80.0, perspective=True, phi=50.0, theta_offset=45.0),
        topics={
            TOPIC_MAP: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            c.topic_points: fl.BaseRendererPointCloudTopicSettings(
                visible=True, point_size=2.0, color_mode="colormap", color_field="z", color_map="turbo"),
            c.topic_particles: fl.BaseRendererPosesTopicSettings(visible=True, type="arrow",
                                                                  arrow_scale=(0.6, 0.08, 0.08)),
            c.topic_pose: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#e53935",
                                                            arrow_scale=(2.0, 0.3, 0.3)),
            c.topic_gt: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#43a047",
                                                          arrow_scale=(2.0, 0.3, 0.3)),
            c.topic_seed: fl.BaseRendererPoseTopicSettings(visible=True, type="arrow", color="#fb8c00",
                                                            arrow_scale=(1.5, 0.25, 0.25)),
            c.topic_seed_cov: fl.BaseRendererSceneUpdateTopicSettings(visible=True),
        }))
    image = fl.ImagePanel(title="BEV (System 1's input)",
                          config=fl.ImageConfig(image_mode=fl.ImageModeConfig(image_topic=c.topic_bev)))
    logs = fl.LogPanel(title="status", config=fl.LogConfig(topic_to_render=c.topic_log, show_name=True))
    side = fl.SplitContainer(direction="column", items=[fl.SplitItem(proportion=1, content=image),
                                                        fl.SplitItem(proportion=1, content=logs)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d), fl.SplitItem(proportion=1, content=side)]))


def layout_json(robot: str = topics.DEFAULT_ROBOT) -> str:
    """The layout as indented JSON (File -> Import layout in the Foxglove app)."""
    return json.dumps(json.loads(layout(robot).to_json()), indent=2) + "\n"

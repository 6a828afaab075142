"""The synthetic stereo world: numpy-only scenes rendered in KITTI layout (``stereo-rcnn synth``).

A scene is a textured ground plane at the camera height, a textured far wall, and 0 to
``max_objects`` cars (a few larger ``Van`` objects as distractors). A body (:mod:`.shapes`) is
a rounded hull with sloped, recessed front and rear and a ground clearance (the road is seen under
the car), a cabin with sloped windshield and rear window, four wheels in cut-out wheel arches; its
union is exactly the label's box. ``SynthSettings(body="box")`` renders the previous world instead
(each object two matte, strongly textured boxes): the exact model of the dense alignment, for tests
of that geometry.

The modules, in the order a frame is made:

- :mod:`.settings`: ``SynthSettings`` (image size, KITTI's P2/P3 scaled to it, ranges, noise), ``SynthError``;
- :mod:`.scenes`: ``Scene`` and ``sample_scene`` (the objects of one frame, rounded as KITTI writes them);
- :mod:`.shapes`: the car and van bodies and their closed-form ray intersections;
- :mod:`.raycast`: the first hit of each camera ray (``RayHits``, ``trace_rays``, ``backproject``);
- :mod:`.textures`, :mod:`.shading`: colours as functions of the 3D surface point, specular paint;
- :mod:`.labelling`: the label_2 lines of the left view (bbox, truncation, occlusion, DontCare);
- :mod:`.render`: ``render_scene`` / ``render_frame`` -> ``Frame`` (images, labels, per-pixel buffers);
- :mod:`.dataset`: ``generate_dataset`` and ``write_frame`` (the KITTI folder and ``synth.json``).

API (used by other packages' tests to make small datasets)::

    from geometry.synth.settings import SynthSettings
    from geometry.synth.render import render_frame, render_scene
    settings = SynthSettings(image_scale=0.5)          # defaults: 1242x375, KITTI's P2/P3
    frame = render_frame(np.random.default_rng(0), settings)
    frame.left, frame.right          # (H, W, 3) uint8 RGB
    frame.labels                     # list[KittiObject], label_2 lines of the left image
    frame.calib                      # KittiCalib (P0-P3, R0_rect = I, Tr_velo_to_cam, Tr_imu_to_velo)
    frame.left_buffers.depth_m       # (H, W) float32 per-pixel buffers, see ViewBuffers
    frame.depth_left                 # same as frame.left_buffers.depth_m

    scene = sample_scene(rng, settings)                 # geometry.synth.scenes; or Scene.from_boxes(...)
    frame = render_scene(scene, settings)
    hits = trace_rays(scene, settings, P, uv)           # geometry.synth.raycast: sub-pixel rays, float64

    generate_dataset(out, count, seed, val_fraction=0.5, progress=True, settings=None,
                     overwrite=False) -> dict   # geometry.synth.dataset; returns the synth.json record
"""

"""The rendered-image path: MuJoCo renders, the CCD model and the OpenCV pose pipeline.

It validates (and, through :mod:`asal_batch.vision.validation`, calibrates) the
statistical camera model of :mod:`asal_batch.sensing`, and plugs into the batch
runner as the rendered camera sensor (:class:`asal_batch.vision.sensor.VisionSensor`;
studies of such episodes, the matched comparison and replay output are in
:mod:`asal_batch.vision.episodes`). Nothing on the batch path imports it.

Modules: :mod:`~asal_batch.vision.scene` (one install's MJCF scene),
:mod:`~asal_batch.vision.render` (offscreen radiance renders),
:mod:`~asal_batch.vision.ccd` (exposure, saturation, blooming, noise),
:mod:`~asal_batch.vision.pipeline` (threshold, blobs, pattern, solvePnP),
:mod:`~asal_batch.vision.projection` (host pinhole projection),
:mod:`~asal_batch.vision.sensor`, :mod:`~asal_batch.vision.episodes`,
:mod:`~asal_batch.vision.replay` (``asal-batch replay``).
"""

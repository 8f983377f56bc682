"""The rendered-image path: MuJoCo renders, the CCD model and the OpenCV pose pipeline.

It validates (and, through :mod:`asal_batch.vision.validation`, calibrates) the
statistical camera model of :mod:`asal_batch.sensing`, and plugs into the batch
runner as the rendered ``vision`` sensor. Nothing on the batch path imports it.
"""

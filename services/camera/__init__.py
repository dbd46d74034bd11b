"""The camera service (one process per camera, H side or V top): grabs frames from a source
(simulator over Zenoh, recorded files, OpenCV capture, GenICam), extracts the particle's
image feature (``vision``), publishes detections and a low-rate preview (ARCHITECTURE §1)."""

"""Frame sources behind one interface (``base.FrameSource``: connect / read / async_read /
disconnect), one small module per backend with its config beside it:

- ``simulator``: CameraFrame messages from the simulator over Zenoh;
- ``files``: a folder of images or a video file (OpenCV), paced at a frame rate;
- ``opencv``: an OpenCV ``VideoCapture`` device (USB, V4L2, RTSP URL);
- ``genicam``: GigE / GenICam cameras (GC2450 via Vimba's GenTL producer) through
  ``harvesters`` (optional extra ``genicam``); imports without the driver and says what is
  missing when connected.
"""

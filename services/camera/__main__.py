"""``python -m services.camera --camera H|V``: see ``services/camera/service.py``."""

import sys

from services.camera.service import CameraService

if __name__ == "__main__":
    sys.exit(CameraService.main())

"""From a photo to the head's coefficients: faces and 68 landmarks found offline, and a landmark fit.

* :mod:`lego.photo.detect`: :func:`detect_faces` (dlib's HOG detector and 68-point predictor, the
  ``photo`` extra), :func:`read_photo`;
* :mod:`lego.photo.embedding`: :class:`LandmarkEmbedding`, where the detector's points lie on the
  surface (:mod:`lego.photo.calibrate` measures it on renders, :mod:`lego.photo.renders`);
* :mod:`lego.photo.fit`: :func:`fit_landmarks`, the identity, expression and camera of a head with
  the 68 landmarks (the ICT head) that reproject onto them.

The application on top, ``lego avatar`` (:mod:`lego.avatar`), stylizes the fitted face.
"""

from __future__ import annotations

from lego.photo.detect import Detection, detect_faces, photo_models_available, read_photo
from lego.photo.embedding import LandmarkEmbedding, landmark_vertices
from lego.photo.fit import FitSettings, LandmarkFit, fit_landmarks

__all__ = ["Detection", "detect_faces", "photo_models_available", "read_photo", "FitSettings", "LandmarkFit",
           "fit_landmarks", "LandmarkEmbedding", "landmark_vertices"]

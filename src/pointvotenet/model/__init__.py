"""What training makes and detection loads: the object's keypoints and surface samples
(``keypoints``), the PointNet classifier and segmenter (``network``) and the checkpoint file
(``checkpoint``)."""

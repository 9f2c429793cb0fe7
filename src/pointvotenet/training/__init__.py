"""Learning an object: training examples from BOP frames (``training_data``,
``dataset_builder``), the training loop (``train``) and the calibration of what a trained run
reports (``calibration``)."""

"""The pipeline, in the order a frame goes through it: the scene stage (``scene``), the
proposal (``proposal``), voting (``voting``), ICP (``icp``), verification (``verification``,
``depth_check``) and acceptance (``acceptance``), composed for one object (``detector``), for
every object of a frame (``model_set``) and over worker processes (``frame_workers``)."""

"""Training: the host loop (``trainer``), the jitted steps (``steps``), the loss-ratio and
learning-rate schedules (``schedules``) and warm starts from another checkpoint (``warm_start``)."""

"""The network: its configuration (:mod:`~deep6dpose.model.config`), torchvision's Mask R-CNN with the pose and
coordinate branches (:mod:`~deep6dpose.model.network`) and the checkpoint file (:mod:`~deep6dpose.model.checkpoint`)."""

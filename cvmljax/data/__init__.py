"""Training data: the array shards (the contract with data_prep), batches and their sharding over
devices, the augmentation presets, background replacement and the occluded copies' cutting."""

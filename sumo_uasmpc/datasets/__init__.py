"""SUMO runs -> predictor training data: sources and splits (``sources``), recording (``recording``, the only SUMO user here), the dataset folder on disk (``store``)."""

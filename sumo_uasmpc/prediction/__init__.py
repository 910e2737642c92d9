"""Trajectory predictors returning Gaussian-mixture forecasts (see ``base.Predictor``)."""

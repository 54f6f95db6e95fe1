"""The vehicles: physical models and onboard software (motors, controller, estimator)."""

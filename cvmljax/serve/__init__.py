"""Serving: the predictor pytree and its jitted network (`network`), export of run folders into
predictor folders (`export`), and estimation from photographs (`predictor`)."""

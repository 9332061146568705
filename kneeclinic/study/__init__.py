"""Headless studies (``kneeclinic batch``): a study file, its plan, its run and its report."""

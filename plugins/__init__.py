"""The built-in kneeclinic plugins, registered through the `kneeclinic` entry-point group like any third-party plugin."""

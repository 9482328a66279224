"""Teaching on the local site: clicks to base-frame points, attitudes from the handheld
device, IK on the shared model, taught paths to checked joint trajectories, and files."""

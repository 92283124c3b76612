"""Process supervisor (`flexhil up`) and the main job (`flexhil demo`)."""

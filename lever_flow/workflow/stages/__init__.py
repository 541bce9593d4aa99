"""One runner per stage kind (``kinds.KINDS`` names them): train, deploy, explain, demonstrate."""

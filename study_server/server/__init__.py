"""The study server: protocol, participant storage, recording, session and game loop."""

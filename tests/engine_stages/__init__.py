"""Small stages used to prove the engine (cache, runner, CLI) before the real stages exist."""

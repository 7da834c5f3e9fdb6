import ascent

run = ascent.train("ppo", "corridor:Corridor-v0", steps=20_000, out="runs/corridor-py",
                   overrides={"num_envs": 4, "num_steps": 128})
print(run)
print(ascent.evaluate(run.run_dir, episodes=20)["mean_return"])  # 1.0: it reaches the goal

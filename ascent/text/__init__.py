"""Text generation as a policy: a small causal transformer, verifiable tasks, and the sequence
estimators (REINFORCE with and without baselines, RLOO, GRPO) of ``ascent.algos.sequence``."""

from ascent.text.model import CharTokenizer, TinyCausalLM, sample
from ascent.text.tasks import TASKS, Task, accuracy, addition, custom, partial_credit, reverse, supervised_warmup
from ascent.text.train import ESTIMATORS, TextConfig, load_text_model, resume_text, train_text

__all__ = ["CharTokenizer", "TinyCausalLM", "sample", "TASKS", "Task", "accuracy", "addition", "custom",
           "partial_credit", "reverse", "supervised_warmup", "ESTIMATORS", "TextConfig", "train_text", "resume_text",
           "load_text_model"]

"""The built-in tokenizers' vocabularies, light enough for the config resolvers (no torch).

fmvla.modules.pi05.tokenizer builds its tokenizers from these; conf/backbone/sim.yaml sizes its embedding
table from them (${fmvla.tokenizer_vocab:...} in fmvla.resolvers).
"""

NUM_SPECIAL = 3  # pad 0, bos 1, eos 2
BYTE_VOCAB = NUM_SPECIAL + 256

# The words of the sim tasks' instructions (fmvla.tasks: buttons, wipe, cups) and of pi0.5's state prompt.
# Append only: a checkpoint's word ids are positions in this tuple.
SIM_WORDS = (
    "Press", "the", "blue", "button", "once", "twice", "three", "times",
    "Wipe", "bowl", "with", "a", "sponge", "back", "and", "forth", "for", "one", "two", "round", "rounds",
    "Find", "block", "under", "cup", "pick", "it", "up", "left", "hand",
    "Task", "State", "Action", ".", ",", ":", ";",
)
WORD_VOCAB = BYTE_VOCAB + len(SIM_WORDS)

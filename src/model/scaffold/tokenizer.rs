//! The scaffold's tokenizer: a byte-level BPE trained by `tokenizers` on a corpus this module
//! generates, wired exactly like SmolVLM-256M-Instruct's (= SmolLM2's) `tokenizer.json`, plus the
//! tokenizer-side HF files (`tokenizer_config.json`, `special_tokens_map.json`, chat template).
//!
//! Layout of the ids (SmolVLM-256M in brackets, `B` = BPE block size, 49152 for the real model):
//! - `0..17`: SmolLM2's special tokens (`<|endoftext|>`, `<|im_start|>`, `<|im_end|>`, ...), which
//!   are also entries of the BPE vocabulary, as in SmolLM2.
//! - `17..273`: the 256 byte-level symbols, then learned merges up to `B - 1`. The last 256 BPE ids
//!   (`B-256..B`) are ordinary merges: the action codec reserves that block.
//! - `B..B+128` (49152..49280): `<global-img>`, `<row_r_col_c>` (r, c in 1..=6, row-major),
//!   `<fake_token_around_image>` (B+37), `<image>` (B+38), `<|reserved_special_token_0..87|>`,
//!   `<end_of_utterance>` (B+127), all special and not normalized. For the tiny preset
//!   (B = 2048): `<global-img>` 2048, `<row_1_col_1>`..`<row_6_col_6>` 2049..2084,
//!   `<fake_token_around_image>` 2085, `<image>` 2086, reserved 2087..2174,
//!   `<end_of_utterance>` 2175.
//!
//! The ByteLevel post-processor (add_prefix_space, no offset trimming) follows the StarCoder-style
//! file SmolLM2 inherits; it only touches offsets, never ids.

use crate::{Error, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Map, Value};
use tokenizers::decoders::byte_level::ByteLevel as ByteLevelDecoder;
use tokenizers::models::bpe::{BpeTrainer, BPE};
use tokenizers::models::TrainerWrapper;
use tokenizers::pre_tokenizers::byte_level::ByteLevel;
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::{AddedToken, Tokenizer};

/// SmolLM2's special tokens, ids 0..17 (`added_tokens_decoder` of SmolLM2's tokenizer_config).
pub const SMOLLM2_SPECIALS: [&str; 17] = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<repo_name>",
    "<reponame>",
    "<file_sep>",
    "<filename>",
    "<gh_stars>",
    "<issue_start>",
    "<issue_comment>",
    "<issue_closed>",
    "<jupyter_start>",
    "<jupyter_text>",
    "<jupyter_code>",
    "<jupyter_output>",
    "<jupyter_script>",
    "<empty_output>",
];

pub const UNK_TOKEN: &str = "<|endoftext|>";
pub const BOS_TOKEN: &str = "<|im_start|>";
pub const PAD_TOKEN: &str = "<|im_end|>";
pub const GLOBAL_IMAGE_TOKEN: &str = "<global-img>";
pub const FAKE_IMAGE_TOKEN: &str = "<fake_token_around_image>";
pub const IMAGE_TOKEN: &str = "<image>";
pub const END_OF_UTTERANCE: &str = "<end_of_utterance>";

/// Number of tokens SmolVLM adds after the BPE block.
pub const N_ADDED: usize = 128;
/// Offset of `<image>` from the end of the BPE block (49190 - 49152).
pub const IMAGE_TOKEN_OFFSET: usize = 38;
/// The tile grid SmolVLM has row/col tokens for.
const MAX_GRID: usize = 6;
/// `<|reserved_special_token_N|>` fill 49191..49279.
const N_RESERVED: usize = 88;

/// SmolVLM's chat template, verbatim (`chat_template.json`; research notes §1.5).
pub const CHAT_TEMPLATE: &str = "<|im_start|>{% for message in messages %}{{message['role'] | capitalize}}{% if message['content'][0]['type'] == 'image' %}{{':'}}{% else %}{{': '}}{% endif %}{% for line in message['content'] %}{% if line['type'] == 'text' %}{{line['text']}}{% elif line['type'] == 'image' %}{{ '<image>' }}{% endif %}{% endfor %}<end_of_utterance>\n{% endfor %}{% if add_generation_prompt %}{{ 'Assistant:' }}{% endif %}";

/// The 128 tokens SmolVLM appends after the BPE block, in id order.
pub fn added_tokens() -> Vec<String> {
    let mut tokens = vec![GLOBAL_IMAGE_TOKEN.to_string()];
    for r in 1..=MAX_GRID {
        for c in 1..=MAX_GRID {
            tokens.push(format!("<row_{r}_col_{c}>"));
        }
    }
    tokens.push(FAKE_IMAGE_TOKEN.into());
    tokens.push(IMAGE_TOKEN.into());
    tokens.extend((0..N_RESERVED).map(|i| format!("<|reserved_special_token_{i}|>")));
    tokens.push(END_OF_UTTERANCE.into());
    debug_assert_eq!(tokens.len(), N_ADDED);
    tokens
}

fn tok_err(msg: impl std::fmt::Display) -> Error {
    Error::Tokenizer {
        path: "<scaffold>".into(),
        msg: msg.to_string(),
    }
}

/// Train the scaffold tokenizer with a BPE block of `bpe_vocab_size` ids (17 specials + 256
/// bytes + merges) followed by SmolVLM's 128 added tokens. Deterministic: the corpus comes from
/// a fixed seed, so every checkpoint of a given vocabulary size shares the same tokenizer.
pub fn build_tokenizer(bpe_vocab_size: usize) -> Result<Tokenizer> {
    let min = SMOLLM2_SPECIALS.len() + 256 + 256;
    if bpe_vocab_size < min {
        return Err(tok_err(format!(
            "BPE vocabulary of {bpe_vocab_size} is too small: it must hold 17 specials, 256 bytes \
             and the 256 merges the action codec reserves (at least {min})"
        )));
    }
    let mut tokenizer = Tokenizer::new(BPE::default());
    smollm2_pipeline(&mut tokenizer);

    let specials: Vec<AddedToken> = SMOLLM2_SPECIALS
        .iter()
        .map(|s| AddedToken::from(*s, true))
        .collect();
    let mut trainer: TrainerWrapper = BpeTrainer::builder()
        .vocab_size(bpe_vocab_size)
        .min_frequency(0)
        .special_tokens(specials)
        // Every byte gets a symbol, so no input byte is ever dropped.
        .initial_alphabet(ByteLevel::alphabet().into_iter().collect())
        .show_progress(false)
        .build()
        .into();
    let corpus = corpus(bpe_vocab_size);
    tokenizer
        .train(&mut trainer, corpus.iter())
        .map_err(tok_err)?;
    let learned = tokenizer.get_vocab_size(false);
    if learned != bpe_vocab_size {
        return Err(tok_err(format!(
            "the BPE trainer stopped at {learned} tokens, short of {bpe_vocab_size}: the corpus \
             has too few distinct pairs"
        )));
    }

    add_smolvlm_tokens(&mut tokenizer, bpe_vocab_size)?;
    Ok(tokenizer)
}

/// SmolLM2's pipeline around a BPE model: no normalizer; Digits(individual) then GPT-2
/// ByteLevel; ByteLevel post-processor (offsets only) and decoder.
pub fn smollm2_pipeline(tokenizer: &mut Tokenizer) {
    tokenizer.with_pre_tokenizer(Some(Sequence::new(vec![
        Digits::new(true).into(),
        ByteLevel::new(false, true, true).into(),
    ])));
    tokenizer.with_post_processor(Some(ByteLevel::new(true, false, true)));
    tokenizer.with_decoder(Some(ByteLevelDecoder::new(true, true, true)));
}

/// Append SmolVLM's 128 added tokens (special, not normalized) after a BPE block of
/// `bpe_vocab_size` ids, checking that each lands on its id.
pub fn add_smolvlm_tokens(tokenizer: &mut Tokenizer, bpe_vocab_size: usize) -> Result<()> {
    let added: Vec<AddedToken> = added_tokens()
        .into_iter()
        .map(|s| AddedToken::from(s, true))
        .collect();
    tokenizer
        .add_special_tokens(added.iter().cloned())
        .map_err(tok_err)?;
    for (offset, token) in added.iter().enumerate() {
        let want = (bpe_vocab_size + offset) as u32;
        if tokenizer.token_to_id(&token.content) != Some(want) {
            return Err(tok_err(format!(
                "{} did not land on id {want}",
                token.content
            )));
        }
    }
    Ok(())
}

/// `tokenizer.json` text (pretty, as HF writes it). Byte-identical for equal tokenizers.
pub fn tokenizer_json(tokenizer: &Tokenizer) -> Result<String> {
    tokenizer.to_string(true).map_err(tok_err)
}

fn added_token_json(t: &AddedToken) -> Value {
    json!({
        "content": t.content,
        "lstrip": t.lstrip,
        "normalized": t.normalized,
        "rstrip": t.rstrip,
        "single_word": t.single_word,
        "special": t.special,
    })
}

/// `tokenizer_config.json` as SmolVLM-256M-Instruct ships it: GPT-2 fast tokenizer class, the
/// special tokens, the processor's image-token attributes and the chat template.
pub fn tokenizer_config(tokenizer: &Tokenizer, model_max_length: usize) -> Value {
    let mut decoder: Vec<(u32, AddedToken)> =
        tokenizer.get_added_tokens_decoder().into_iter().collect();
    decoder.sort_by_key(|(id, _)| *id);
    let added_tokens_decoder: Map<String, Value> = decoder
        .iter()
        .map(|(id, t)| (id.to_string(), added_token_json(t)))
        .collect();
    json!({
        "add_prefix_space": false,
        "added_tokens_decoder": added_tokens_decoder,
        "additional_special_tokens": [FAKE_IMAGE_TOKEN, IMAGE_TOKEN, END_OF_UTTERANCE],
        "bos_token": BOS_TOKEN,
        "chat_template": CHAT_TEMPLATE,
        "clean_up_tokenization_spaces": false,
        "end_of_utterance_token": END_OF_UTTERANCE,
        "eos_token": END_OF_UTTERANCE,
        "extra_special_tokens": {
            "end_of_utterance_token": END_OF_UTTERANCE,
            "fake_image_token": FAKE_IMAGE_TOKEN,
            "global_image_token": GLOBAL_IMAGE_TOKEN,
            "image_token": IMAGE_TOKEN,
        },
        "fake_image_token": FAKE_IMAGE_TOKEN,
        "global_image_token": GLOBAL_IMAGE_TOKEN,
        "image_token": IMAGE_TOKEN,
        "model_max_length": model_max_length,
        "pad_token": PAD_TOKEN,
        "processor_class": "Idefics3Processor",
        "tokenizer_class": "GPT2Tokenizer",
        "truncation_side": "left",
        "unk_token": UNK_TOKEN,
        "vocab_size": tokenizer.get_vocab_size(false),
    })
}

/// `special_tokens_map.json`.
pub fn special_tokens_map() -> Value {
    let entry = |content: &str| {
        json!({
            "content": content,
            "lstrip": false,
            "normalized": false,
            "rstrip": false,
            "single_word": false,
        })
    };
    json!({
        "additional_special_tokens": [
            entry(FAKE_IMAGE_TOKEN),
            entry(IMAGE_TOKEN),
            entry(END_OF_UTTERANCE),
        ],
        "bos_token": entry(BOS_TOKEN),
        "eos_token": entry(END_OF_UTTERANCE),
        "pad_token": entry(PAD_TOKEN),
        "unk_token": entry(UNK_TOKEN),
    })
}

/// `chat_template.json` (what the HF processor reads).
pub fn chat_template_json() -> Value {
    json!({ "chat_template": CHAT_TEMPLATE })
}

/// Fixed seed of the corpus generator: the tokenizer does not depend on the weights' seed.
const CORPUS_SEED: u64 = 0x5343_4146_464f_4c44;

/// Frequent real words, so that the learned merges look like a tokenizer's (whole-word tokens
/// for common English and for the words of robot instructions and chat turns).
const ENGLISH: &str = "the of and to a in is it you that he was for on are with as I his they be \
at one have this from or had by hot word but what some we can out other were all there when up \
use your how said an each she which do their time if will way about many then them write would \
like so these her long make thing see him two has look more day could go come did number sound \
no most people my over know water than call first who may down side been now find any new work \
part take get place made live where after back little only round man year came show every good \
me give our under name very through just form sentence great think say help low line differ turn \
cause much mean before move right boy old too same tell does set three want air well also play \
small end put home read hand port large spell add even land here must big high such follow act \
why ask men change went light kind off need house picture try us again animal point mother world \
near build self earth father head stand own page should country found answer school grow study \
still learn plant cover food sun four between state keep eye never last let thought city tree \
cross farm hard start might story saw far sea draw left late run don't while press close night \
real life few north open seem together next white children begin got walk example ease paper \
group always music those both mark often letter until mile river car feet care second book carry \
took science eat room friend began idea fish mountain stop once base hear horse cut sure watch \
color face wood main enough plain girl usual young ready above ever red list though feel talk \
bird soon body dog family direct pose leave song measure door product black short numeral class \
wind question happen complete ship area half rock order fire south problem piece told knew pass \
since top whole king space heard best hour better true during hundred five remember step early \
hold west ground interest reach fast verb sing listen six table travel less morning ten simple \
several vowel toward war lay against pattern slow center love person money serve appear road map \
rain rule govern pull cold notice voice unit power town fine certain fly fall lead cry dark \
machine note wait plan figure star box noun field rest correct able pound done beauty drive stood \
contain front teach week final gave green oh quick develop ocean warm free minute strong special \
mind behind clear tail produce fact street inch multiply nothing course stay wheel full force \
blue object decide surface deep moon island foot system busy test record boat common gold \
possible plane stead dry wonder laugh thousand ago ran check game shape equate miss brought heat \
snow tire bring yes distant fill east paint language among robot forward backward rotate speed \
velocity linear angular meter meters second seconds obstacle camera image frame action policy \
navigate corridor wall doorway target goal arrive slowly quickly degrees centimeters straight \
avoid approach follow hallway kitchen table chair charger dock station describe instruction \
User Assistant System Answer Question Image Describe What Where How Move Turn Stop Go The This \
It A An In On Please Yes No";

/// Non-Latin and accented words, so merges of multi-byte UTF-8 sequences are learned too.
const UNICODE_WORDS: &[&str] = &[
    "café",
    "naïve",
    "über",
    "straße",
    "façade",
    "año",
    "niño",
    "Ångström",
    "résumé",
    "déjà",
    "λόγος",
    "ρομπότ",
    "привет",
    "робот",
    "мир",
    "вперёд",
    "机器人",
    "前进",
    "左转",
    "右转",
    "停止",
    "ロボット",
    "前へ",
    "로봇",
    "앞으로",
    "مرحبا",
    "روبوت",
    "שלום",
    "नमस्ते",
    "🤖",
    "👍",
    "🚀",
    "→",
    "°",
    "±",
    "µs",
    "…",
    "—",
    "“",
    "”",
];

const ONSETS: &[&str] = &[
    "", "b", "c", "d", "f", "g", "h", "j", "k", "l", "m", "n", "p", "qu", "r", "s", "t", "v", "w",
    "y", "z", "bl", "br", "ch", "cl", "cr", "dr", "fl", "fr", "gl", "gr", "pl", "pr", "sc", "sh",
    "sk", "sl", "sm", "sn", "sp", "st", "sw", "th", "tr", "wh",
];
const NUCLEI: &[&str] = &[
    "a", "e", "i", "o", "u", "y", "ai", "au", "ea", "ee", "ei", "ie", "io", "oa", "oo", "ou",
];
const CODAS: &[&str] = &[
    "", "", "", "b", "ck", "d", "ft", "g", "k", "l", "ll", "lt", "m", "mp", "n", "nd", "ng", "nk",
    "nt", "p", "r", "rd", "rk", "rm", "rn", "rt", "s", "sh", "ss", "st", "t", "th", "x",
];
const PUNCT: &[&str] = &[",", ".", ";", ":", "!", "?", "'s", ")", "\"", "..."];

/// Zipf(1) sampler over ranks `0..n`.
struct Zipf {
    cumulative: Vec<f64>,
}

impl Zipf {
    fn new(n: usize) -> Self {
        let mut total = 0.0;
        let cumulative = (0..n)
            .map(|rank| {
                total += 1.0 / (rank as f64 + 1.0);
                total
            })
            .collect();
        Self { cumulative }
    }
    fn sample(&self, rng: &mut impl Rng) -> usize {
        let total = *self.cumulative.last().expect("non-empty");
        let x = rng.random::<f64>() * total;
        self.cumulative.partition_point(|&c| c <= x)
    }
}

fn pick<'a>(rng: &mut impl Rng, items: &[&'a str]) -> &'a str {
    items[rng.random_range(0..items.len())]
}

fn pseudo_word(rng: &mut impl Rng) -> String {
    let syllables = 1 + rng.random_range(0..4) + usize::from(rng.random_bool(0.3));
    (0..syllables)
        .map(|_| [pick(rng, ONSETS), pick(rng, NUCLEI), pick(rng, CODAS)].concat())
        .collect()
}

/// The training corpus: prose mixing English, a Zipf-distributed pseudo-word lexicon (sized to
/// the vocabulary, so the trainer always finds enough distinct pairs), unicode, numbers, chat
/// turns and code. Lines, not one string, so `tokenizers` can count words in parallel.
fn corpus(bpe_vocab_size: usize) -> Vec<String> {
    let mut rng = ChaCha8Rng::seed_from_u64(CORPUS_SEED);
    let english: Vec<&str> = ENGLISH.split_whitespace().collect();
    let lexicon: Vec<String> = {
        let mut seen = std::collections::HashSet::new();
        let target = 2 * bpe_vocab_size;
        let mut words = Vec::with_capacity(target);
        while words.len() < target {
            let w = pseudo_word(&mut rng);
            if seen.insert(w.clone()) {
                words.push(w);
            }
        }
        words
    };
    let zipf_en = Zipf::new(english.len());
    let zipf_lex = Zipf::new(lexicon.len());
    let word = |rng: &mut ChaCha8Rng| -> String {
        let roll = rng.random::<f64>();
        let mut w = if roll < 0.45 {
            english[zipf_en.sample(rng)].to_string()
        } else if roll < 0.97 {
            lexicon[zipf_lex.sample(rng)].clone()
        } else {
            pick(rng, UNICODE_WORDS).to_string()
        };
        match rng.random_range(0..40) {
            0 => w = w.to_uppercase(),
            1..=4 => {
                let mut c = w.chars();
                if let Some(first) = c.next() {
                    w = first.to_uppercase().chain(c).collect();
                }
            }
            5 => w = format!("{w}_{}", lexicon[zipf_lex.sample(rng)]),
            _ => {}
        }
        w
    };
    let lines = bpe_vocab_size;
    let mut out = Vec::with_capacity(lines);
    for _ in 0..lines {
        let mut line = String::new();
        match rng.random_range(0..10) {
            // Chat turns as SmolVLM formats them (special tokens themselves stay out: they are
            // matched before the BPE ever sees them).
            0 => {
                let n = rng.random_range(2..8);
                let instruction: Vec<String> = (0..n).map(|_| word(&mut rng)).collect();
                line.push_str(&format!(
                    "User:{}\nAssistant: {} {:.2} {}\n",
                    instruction.join(" "),
                    word(&mut rng),
                    rng.random_range(-2.0..2.0),
                    word(&mut rng)
                ));
            }
            // Code-like lines: identifiers, brackets, indentation runs.
            1 => {
                let indent = " ".repeat(4 * rng.random_range(0..4));
                line.push_str(&format!(
                    "{indent}def {}_{}({}, {}={}):\n{indent}    return {}[{}] * {}\n",
                    word(&mut rng).to_lowercase(),
                    word(&mut rng).to_lowercase(),
                    word(&mut rng).to_lowercase(),
                    word(&mut rng).to_lowercase(),
                    rng.random_range(0..1000),
                    word(&mut rng).to_lowercase(),
                    rng.random_range(0..64),
                    rng.random_range(0.0..10.0f32),
                ));
            }
            _ => {
                let n = rng.random_range(4..16);
                for i in 0..n {
                    if i > 0 {
                        line.push(' ');
                    }
                    if rng.random_range(0..12) == 0 {
                        line.push_str(&rng.random_range(0..100_000).to_string());
                    } else {
                        line.push_str(&word(&mut rng));
                    }
                    if rng.random_range(0..6) == 0 {
                        line.push_str(pick(&mut rng, PUNCT));
                    }
                }
                line.push_str(if rng.random_bool(0.2) { "\n\n" } else { "\n" });
            }
        }
        out.push(line);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn added_tokens_sit_at_smolvlm_offsets() {
        let t = added_tokens();
        assert_eq!(t.len(), N_ADDED);
        assert_eq!(t[0], GLOBAL_IMAGE_TOKEN);
        // id = 49152 + (r-1)*6 + c
        assert_eq!(t[1], "<row_1_col_1>");
        assert_eq!(t[(3 - 1) * 6 + 4], "<row_3_col_4>");
        assert_eq!(t[36], "<row_6_col_6>");
        assert_eq!(t[37], FAKE_IMAGE_TOKEN);
        assert_eq!(t[IMAGE_TOKEN_OFFSET], IMAGE_TOKEN);
        assert_eq!(t[39], "<|reserved_special_token_0|>");
        assert_eq!(t[126], "<|reserved_special_token_87|>");
        assert_eq!(t[127], END_OF_UTTERANCE);
    }

    #[test]
    fn too_small_vocab_is_refused() {
        let e = build_tokenizer(300).unwrap_err().to_string();
        assert!(e.contains("too small"), "{e}");
    }
}

#!/usr/bin/env python3
"""Diagnostic, not a training route: can the checkpoint's connector + text model learn the turn rate
from its frozen tower at all? Full-parameter AdamW on the action tokens (the fine-tune's bins
codec, read from a fine-tune's contract.json), tower frozen, batch 16, one 256 px tile per frame;
prints the validation angular_z MAE (argmax bin centre, linear token teacher-forced) every 100
steps beside the constant (train median). Used for docs/recipes.md "Why the policy does not steer".

    python research/probes/probe_full_finetune.py DATA CHECKPOINT CONTRACT.json STEPS LR
"""
import json,sys,torch,numpy as np
from PIL import Image
from transformers import AutoProcessor, Idefics3ForConditionalGeneration
torch.manual_seed(0)
d,m,contract,steps,lr=sys.argv[1],sys.argv[2],sys.argv[3],int(sys.argv[4]),float(sys.argv[5])
proc=AutoProcessor.from_pretrained(m); proc.image_processor.size={'longest_edge':256}
model=Idefics3ForConditionalGeneration.from_pretrained(m)
cj=json.load(open(contract)); c=cj['codec']; ids=c['token_ids']; R=c['ranges']; nb=c['n_bins']; end=cj['end_token_id']
# answer position -> dimension (the contract's codec.order, natural when absent)
order=[cj['action_names'].index(n) for n in c.get('order',cj['action_names'])]
def tok(v,r):
  x=(v-r['min'])/(r['max']-r['min']); return ids[min(nb-1,max(0,int(x*nb)))]
def center(t,r): k=ids.index(t); return r['min']+(k+0.5)*(r['max']-r['min'])/nb
rows=[json.loads(l) for l in open(d+'/frames.jsonl')]
val=set(json.load(open(d+'/splits.json'))['val'])
ex=[]
with torch.no_grad():
  for r in rows:
    im=Image.open(f"{d}/{r['image']}").convert('RGB')
    msgs=[{"role":"user","content":[{"type":"image"},{"type":"text","text":r['instruction']}]}]
    x=proc(text=proc.apply_chat_template(msgs,add_generation_prompt=True),images=[im],return_tensors='pt')
    vis=model.model.vision_model(pixel_values=x['pixel_values'][0]).last_hidden_state
    tgt=[tok(r['action'][d],R[d]) for d in order]+[end]
    ex.append((x['input_ids'][0],vis,tgt,r['action'],r['episode'] in val))
model.model.vision_model.requires_grad_(False)
params=[p for n,p in model.named_parameters() if p.requires_grad]
opt=torch.optim.AdamW(params,lr,weight_decay=0.0)
img_id=model.config.image_token_id
def logits_of(e):
  ii,vis,tgt,_,_=e
  seq=torch.cat([ii,torch.tensor(tgt[:-1])])
  emb=model.model.text_model.get_input_embeddings()(seq)
  f=model.model.connector(vis).reshape(-1,emb.shape[-1])
  emb=emb.clone(); emb[seq==img_id]=f
  out=model.model.text_model(inputs_embeds=emb[None]).last_hidden_state
  return model.lm_head(out[0,len(ii)-1:])
tr=[e for e in ex if not e[4]]; va=[e for e in ex if e[4]]
def evaluate():
  with torch.no_grad():
    err=[];
    for e in va:
      lg=logits_of(e); t1=int(lg[order.index(1)].argmax())
      err.append(abs(center(t1,R[1])-e[3][1]) if t1 in ids else 1.0)
    return float(np.mean(err))
ys=np.array([e[3][1] for e in tr]); yv=np.array([e[3][1] for e in va])
print('const',round(float(np.abs(np.median(ys)-yv).mean()),4), flush=True)
for s in range(1,steps+1):
  b=[tr[i] for i in torch.randint(len(tr),(16,))]
  loss=sum(torch.nn.functional.cross_entropy(logits_of(e),torch.tensor(e[2])) for e in b)/16
  opt.zero_grad(); loss.backward(); opt.step()
  if s%100==0: print(s,round(loss.item(),3),'val angular MAE',round(evaluate(),4), flush=True)
